#pragma once
// The project's one gradient-check harness. For a closure f() -> Tensor and the leaf tensors it reads
// (`wrt`, float64, requires_grad), it compares the full analytic Jacobian (one backward per output
// element) with central differences. Every input gradient is pre-filled with random values before each
// backward, so an op that overwrites instead of accumulating (+=) fails the check.
#include <gtest/gtest.h>

#include <cmath>
#include <functional>
#include <sstream>
#include <string>
#include <vector>

#include "core/autograd.h"
#include "core/tensor.h"

namespace wm::testing {

struct GradCheckOptions {
  double eps = 1e-6;
  double atol = 1e-7;
  double rtol = 1e-5;
};

inline ::testing::AssertionResult gradcheck(const std::function<Tensor()>& f, const std::vector<Tensor>& wrt,
                                            GradCheckOptions opt = {}) {
  for (const Tensor& t : wrt) {
    if (t.dtype() != DType::F64) return ::testing::AssertionFailure() << "gradcheck: inputs must be float64";
    if (!t.is_leaf() || !t.requires_grad())
      return ::testing::AssertionFailure() << "gradcheck: inputs must be leaves with requires_grad";
  }
  Tensor y0 = f();
  if (!y0.requires_grad())
    return ::testing::AssertionFailure() << "gradcheck: output has no autograd history";
  const int64_t m = y0.numel();
  std::vector<std::vector<double>> analytic(wrt.size()), numeric(wrt.size());
  for (size_t k = 0; k < wrt.size(); ++k) {
    analytic[k].assign(m * wrt[k].numel(), 0.0);
    numeric[k].assign(m * wrt[k].numel(), 0.0);
  }

  // Analytic: row j of the Jacobian from a backward with a one-hot output gradient.
  Rng prefill_rng(12345);
  for (int64_t j = 0; j < m; ++j) {
    std::vector<Tensor> prefill;
    for (const Tensor& t : wrt) {
      Tensor p = Tensor::randn(t.shape(), prefill_rng, DType::F64);
      Tensor g = Tensor::empty(t.shape(), DType::F64);
      g.copy_(p);
      const_cast<Tensor&>(t).set_grad(g);
      prefill.push_back(p);
    }
    Tensor y = f();
    std::vector<double> onehot(m, 0.0);
    onehot[j] = 1.0;
    y.backward(Tensor::from_vector(onehot, y.shape(), DType::F64));
    for (size_t k = 0; k < wrt.size(); ++k) {
      std::vector<double> g = wrt[k].grad().to_vector(), p = prefill[k].to_vector();
      for (int64_t i = 0; i < wrt[k].numel(); ++i) analytic[k][j * wrt[k].numel() + i] = g[i] - p[i];
    }
  }
  for (const Tensor& t : wrt) const_cast<Tensor&>(t).clear_grad();

  // Numeric: column i from central differences of every output.
  for (size_t k = 0; k < wrt.size(); ++k) {
    Tensor t = wrt[k];
    if (!t.is_contiguous()) return ::testing::AssertionFailure() << "gradcheck: inputs must be contiguous";
    double* p = t.data<double>();
    const int64_t n = t.numel();
    for (int64_t i = 0; i < n; ++i) {
      double orig = p[i];
      std::vector<double> plus, minus;
      {
        NoGradGuard ng;
        p[i] = orig + opt.eps;
        plus = f().to_vector();
        p[i] = orig - opt.eps;
        minus = f().to_vector();
      }
      p[i] = orig;
      for (int64_t j = 0; j < m; ++j) numeric[k][j * n + i] = (plus[j] - minus[j]) / (2 * opt.eps);
    }
  }

  double worst = 0;
  std::ostringstream msg;
  int reported = 0;
  for (size_t k = 0; k < wrt.size(); ++k) {
    const int64_t n = wrt[k].numel();
    for (int64_t idx = 0; idx < m * n; ++idx) {
      double a = analytic[k][idx], b = numeric[k][idx];
      double err = std::abs(a - b), tol = opt.atol + opt.rtol * std::abs(b);
      if (!(err <= tol)) {
        worst = std::max(worst, err);
        if (reported++ < 5)
          msg << "\n  input " << k << " " << wrt[k].str() << " d out[" << idx / n << "] / d in[" << idx % n
              << "]: analytic " << a << " vs numeric " << b;
      }
    }
  }
  if (reported)
    return ::testing::AssertionFailure()
           << reported << " Jacobian entries off (max err " << worst << ")" << msg.str();
  return ::testing::AssertionSuccess();
}

// A float64 leaf with values from N(0, 1) (or uniform in [lo, hi]) that collects gradients.
inline Tensor leaf(const Shape& shape, uint64_t seed, double lo = 0, double hi = 0) {
  Rng rng(seed);
  Tensor t =
      hi > lo ? Tensor::uniform(shape, rng, lo, hi, DType::F64) : Tensor::randn(shape, rng, DType::F64);
  t.set_requires_grad(true);
  return t;
}

}  // namespace wm::testing
