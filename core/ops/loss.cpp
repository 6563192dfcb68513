// Losses and reductions: forward and backward side by side. Whole-tensor sums run over fixed chunks of
// elements with per-chunk float64 partials combined in chunk order, so the result does not depend on the
// thread count and float32 inputs lose no precision to long accumulations.
#include "core/ops/loss.h"

#include <cmath>
#include <stdexcept>
#include <vector>

#include "core/autograd.h"
#include "core/parallel.h"

namespace wm {

namespace {

constexpr int64_t kSumChunk = 8192;

// Σ over [0, n) where f(i0, i1) returns the float64 sum of one chunk.
template <class F>
double chunked_sum(int64_t n, F&& f) {
  const int64_t chunks = (n + kSumChunk - 1) / kSumChunk;
  if (chunks <= 1) return n > 0 ? f(int64_t(0), n) : 0.0;
  std::vector<double> part(chunks);
  parallel_for(chunks, 4 * n, [&](int64_t c0, int64_t c1) {
    for (int64_t c = c0; c < c1; ++c) part[c] = f(c * kSumChunk, std::min(n, (c + 1) * kSumChunk));
  });
  double s = 0;
  for (double p : part) s += p;
  return s;
}

// Σ f(i) over [i0, i1) in float64, vectorized.
template <class F>
double sum_range(int64_t i0, int64_t i1, F&& f) {
  double s = 0;
#pragma omp simd reduction(+ : s)
  for (int64_t i = i0; i < i1; ++i) s += f(i);
  return s;
}

Tensor contiguous_nograd(const Tensor& t) {
  NoGradGuard ng;
  return t.contiguous();
}

void check_same_shape(const Tensor& a, const Tensor& b, const char* op, const char* na, const char* nb) {
  if (a.shape() != b.shape())
    throw std::invalid_argument(std::string(op) + ": " + na + " " + a.shape().str() + " and " + nb + " " +
                                b.shape().str() + " must have the same shape");
  check_same_dtype(a, b, op);
}

// ------------------------------------------------------------------------------------------- pointwise
// losses

// Each functor: the loss f(d) and its derivative df(d) of the difference d = pred - target.
struct MseF {
  static constexpr const char* name = "mse_loss";
  template <class T>
  T f(T d) const {
    return d * d;
  }
  template <class T>
  T df(T d) const {
    return T(2) * d;
  }
};
struct SmoothL1F {
  static constexpr const char* name = "smooth_l1_loss";
  double beta;
  template <class T>
  T f(T d) const {
    T a = std::abs(d);
    return a < T(beta) ? T(0.5) * d * d / T(beta) : a - T(0.5 * beta);
  }
  template <class T>
  T df(T d) const {
    if (std::abs(d) < T(beta)) return d / T(beta);
    return d > 0 ? T(1) : (d < 0 ? T(-1) : T(0));
  }
};

// pred, target (N,) contiguous; g a 0-d gradient:  dpred += g/N · f'(d),  dtarget -= g/N · f'(d).
template <class F>
struct PointwiseLossNode : Node {
  F fn;
  Tensor pred, target;  // contiguous copies (or the inputs themselves)
  explicit PointwiseLossNode(F f) : fn(f) {}
  const char* name() const override { return F::name; }
  void backward(const Tensor& g) override {
    const bool need_p = inputs[0].requires_grad(), need_t = inputs[1].requires_grad();
    const int64_t n = pred.numel();
    if (n == 0) return;
    WM_DISPATCH(g.dtype(), T, {
      const T s = T(g.item() / double(n));
      const T *pp = pred.data<T>(), *tp = target.data<T>();
      T* dp = need_p ? grad_buffer(inputs[0]).data<T>() : nullptr;
      T* dt = need_t ? grad_buffer(inputs[1]).data<T>() : nullptr;
      parallel_for(n, 4 * n, [&](int64_t i0, int64_t i1) {
        if (dp) {
          WM_SIMD
          for (int64_t i = i0; i < i1; ++i) dp[i] += s * fn.template df<T>(pp[i] - tp[i]);
        }
        if (dt) {
          WM_SIMD
          for (int64_t i = i0; i < i1; ++i) dt[i] -= s * fn.template df<T>(pp[i] - tp[i]);
        }
      });
    });
  }
};

// pred, target (any shape, equal) -> mean f(pred - target), 0-d.
template <class F>
Tensor pointwise_loss(const Tensor& pred_in, const Tensor& target_in, F fn) {
  check_same_shape(pred_in, target_in, F::name, "pred", "target");
  Tensor pred = contiguous_nograd(pred_in), target = contiguous_nograd(target_in);
  const int64_t n = pred.numel();
  double total = 0;
  WM_DISPATCH(pred.dtype(), T, {
    const T *pp = pred.data<T>(), *tp = target.data<T>();
    total = chunked_sum(n, [&](int64_t i0, int64_t i1) {
      return sum_range(i0, i1, [&](int64_t i) { return double(fn.template f<T>(pp[i] - tp[i])); });
    });
  });
  Tensor out = Tensor::scalar(total / double(n), pred.dtype());
  if (auto* node = record<PointwiseLossNode<F>>(out, {pred_in, target_in}, fn)) {
    node->pred = pred.detach();
    node->target = target.detach();
  }
  return out;
}

// ------------------------------------------------------------------------------------------- cosine
// similarity

// a, b viewed as (O,D,I) with D the reduced dim; row r = (o, i) holds D values at stride I.
struct RowLayout {
  int64_t O = 1, D = 1, I = 1;
  int64_t rows() const { return O * I; }
  int64_t base(int64_t r) const { return (r / I) * D * I + r % I; }
};

// Row r of a, b -> y[r] = Σab / max(|a||b|, eps) and stats sa[r] = Σa², sb[r] = Σb².
template <class T>
void cosine_rows(const T* a, const T* b, T* y, T* sa, T* sb, const RowLayout& l, T eps, int64_t r0,
                 int64_t r1) {
  for (int64_t r = r0; r < r1; ++r) {
    const T *ar = a + l.base(r), *br = b + l.base(r);
    const int64_t st = l.I;
    T ab = 0, aa = 0, bb = 0;
#pragma omp simd reduction(+ : ab, aa, bb)
    for (int64_t d = 0; d < l.D; ++d) {
      T x = ar[d * st], z = br[d * st];
      ab += x * z, aa += x * x, bb += z * z;
    }
    y[r] = ab / std::max(std::sqrt(aa) * std::sqrt(bb), eps);
    if (sa) sa[r] = aa, sb[r] = bb;
  }
}

// With den = |a||b| > eps:  da += g (b/den - y a/Σa²),  db += g (a/den - y b/Σb²); otherwise the
// denominator is the constant eps and da += g b/eps, db += g a/eps.
struct CosineNode : Node {
  RowLayout layout;
  double eps;
  Tensor a, b, y, stats;  // contiguous a, b; output y (rows,); stats (2, rows): Σa², Σb²
  CosineNode(RowLayout l, double e) : layout(l), eps(e) {}
  const char* name() const override { return "cosine_similarity"; }
  void backward(const Tensor& g_in) override {
    const bool need_a = inputs[0].requires_grad(), need_b = inputs[1].requires_grad();
    Tensor g = contiguous_nograd(g_in);
    const RowLayout l = layout;
    WM_DISPATCH(g.dtype(), T, {
      const T *ap = a.data<T>(), *bp = b.data<T>(), *yp = y.data<T>(), *gp = g.data<T>();
      const T *sa = stats.data<T>(), *sb = sa + l.rows();
      T* da = need_a ? grad_buffer(inputs[0]).data<T>() : nullptr;
      T* db = need_b ? grad_buffer(inputs[1]).data<T>() : nullptr;
      parallel_for(l.rows(), 8 * a.numel(), [&](int64_t r0, int64_t r1) {
        for (int64_t r = r0; r < r1; ++r) {
          const int64_t o = l.base(r), st = l.I;
          const T norm = std::sqrt(sa[r]) * std::sqrt(sb[r]);
          const bool clamped = !(norm > T(eps));
          const T inv_den = T(1) / (clamped ? T(eps) : norm), gr = gp[r], yr = yp[r];
          const T ka = clamped ? T(0) : yr / sa[r], kb = clamped ? T(0) : yr / sb[r];
          if (da) {
            WM_SIMD
            for (int64_t d = 0; d < l.D; ++d)
              da[o + d * st] += gr * (bp[o + d * st] * inv_den - ka * ap[o + d * st]);
          }
          if (db) {
            WM_SIMD
            for (int64_t d = 0; d < l.D; ++d)
              db[o + d * st] += gr * (ap[o + d * st] * inv_den - kb * bp[o + d * st]);
          }
        }
      });
    });
  }
};

// ------------------------------------------------------------------------------------------- masked mean

// x, mask (N,) contiguous (mask already broadcast to x): dx += g · mask / den.
struct MaskedMeanNode : Node {
  Tensor mask;  // broadcast to x's shape, contiguous, x's dtype
  double den;
  explicit MaskedMeanNode(double d) : den(d) {}
  const char* name() const override { return "masked_mean"; }
  void backward(const Tensor& g) override {
    if (!inputs[0].requires_grad()) return;
    WM_DISPATCH(g.dtype(), T, {
      const T s = T(g.item() / den);
      const T* mp = mask.data<T>();
      T* dx = grad_buffer(inputs[0]).data<T>();
      const int64_t n = mask.numel();
      parallel_for(n, 2 * n, [&](int64_t i0, int64_t i1) {
        WM_SIMD
        for (int64_t i = i0; i < i1; ++i) dx[i] += s * mp[i];
      });
    });
  }
};

}  // namespace

Tensor mse_loss(const Tensor& pred, const Tensor& target) { return pointwise_loss(pred, target, MseF{}); }

Tensor smooth_l1_loss(const Tensor& pred, const Tensor& target, double beta) {
  if (!(beta >= 0))
    throw std::invalid_argument("smooth_l1_loss: beta must be >= 0, got " + std::to_string(beta) + " (pred " +
                                pred.shape().str() + ")");
  return pointwise_loss(pred, target, SmoothL1F{beta});
}

Tensor cosine_similarity(const Tensor& a_in, const Tensor& b_in, int dim_in, double eps) {
  check_same_shape(a_in, b_in, "cosine_similarity", "a", "b");
  if (a_in.dim() == 0) throw std::invalid_argument("cosine_similarity: inputs " + a_in.str() + " are 0-d");
  const int dim = normalize_dim(dim_in, a_in.dim(), "cosine_similarity");
  Tensor a = contiguous_nograd(a_in), b = contiguous_nograd(b_in);
  RowLayout l;
  Shape out_shape;
  for (int i = 0; i < a.dim(); ++i) {
    if (i < dim) l.O *= a.size(i);
    if (i == dim) l.D = a.size(i);
    if (i > dim) l.I *= a.size(i);
    if (i != dim) out_shape.push_back(a.size(i));
  }
  const bool save = needs_history({&a_in, &b_in});
  Tensor y = Tensor::empty(out_shape, a.dtype());
  Tensor stats = save ? Tensor::empty({2, l.rows()}, a.dtype()) : Tensor();
  WM_DISPATCH(a.dtype(), T, {
    const T *ap = a.data<T>(), *bp = b.data<T>();
    T* yp = y.data<T>();
    T* sa = save ? stats.data<T>() : nullptr;
    T* sb = save ? sa + l.rows() : nullptr;
    parallel_for(l.rows(), 6 * a.numel(),
                 [&](int64_t r0, int64_t r1) { cosine_rows<T>(ap, bp, yp, sa, sb, l, T(eps), r0, r1); });
  });
  if (auto* node = record<CosineNode>(y, {a_in, b_in}, l, eps)) {
    node->a = a.detach();
    node->b = b.detach();
    node->y = y.detach();
    node->stats = stats;
  }
  return y;
}

Tensor masked_mean(const Tensor& x_in, const Tensor& mask_in) {
  if (broadcast_shapes(mask_in.shape(), x_in.shape(), "masked_mean") != x_in.shape())
    throw std::invalid_argument("masked_mean: mask " + mask_in.shape().str() + " does not broadcast to x " +
                                x_in.shape().str());
  Tensor x = contiguous_nograd(x_in), mask;
  if (mask_in.shape() == x.shape() && mask_in.dtype() == x.dtype() && mask_in.is_contiguous()) {
    mask = mask_in.detach();
  } else {
    NoGradGuard ng;
    mask = Tensor::empty(x.shape(), x.dtype());
    mask.copy_(mask_in.detach().expand(x.shape()));
  }
  const int64_t n = x.numel();
  double num = 0, cnt = 0;
  WM_DISPATCH(x.dtype(), T, {
    const T *xp = x.data<T>(), *mp = mask.data<T>();
    num = chunked_sum(n, [&](int64_t i0, int64_t i1) {
      return sum_range(i0, i1, [&](int64_t i) { return double(xp[i]) * double(mp[i]); });
    });
    cnt = chunked_sum(n, [&](int64_t i0, int64_t i1) {
      return sum_range(i0, i1, [&](int64_t i) { return double(mp[i]); });
    });
  });
  const double den = std::max(cnt, 1e-12);
  Tensor out = Tensor::scalar(num / den, x.dtype());
  if (auto* node = record<MaskedMeanNode>(out, {x_in}, den)) node->mask = mask;
  return out;
}

}  // namespace wm
