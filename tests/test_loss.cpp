// Losses and reductions: gradient checks for both operands, values against direct formulas, errors.
#include <gtest/gtest.h>

#include <cmath>
#include <vector>

#include "core/ops/loss.h"
#include "gradcheck.h"

using namespace wm;
using wm::testing::gradcheck;
using wm::testing::leaf;

namespace {

template <class Fn>
void expect_throw_containing(Fn&& fn, const std::vector<std::string>& parts) {
  try {
    fn();
    FAIL() << "expected std::invalid_argument";
  } catch (const std::invalid_argument& e) {
    std::string m = e.what();
    for (const auto& p : parts) EXPECT_NE(m.find(p), std::string::npos) << "'" << p << "' not in: " << m;
  }
}

}  // namespace

TEST(Loss, MseGradientsAndValue) {
  Tensor p = leaf({2, 3, 4}, 1), t = leaf({2, 3, 4}, 2);
  EXPECT_TRUE(gradcheck([&] { return mse_loss(p, t); }, {p, t}));
  EXPECT_TRUE(gradcheck([&] { return mse_loss(p.transpose(0, 2), t.transpose(0, 2)); }, {p, t}));
  Tensor l = mse_loss(p, t);
  EXPECT_EQ(l.dim(), 0);
  std::vector<double> pv = p.to_vector(), tv = t.to_vector();
  double ref = 0;
  for (size_t i = 0; i < pv.size(); ++i) ref += (pv[i] - tv[i]) * (pv[i] - tv[i]);
  EXPECT_NEAR(l.item(), ref / pv.size(), 1e-14);
}

TEST(Loss, SmoothL1BothBranches) {
  // Differences straddle beta: |d| < beta uses 0.5 d²/beta, |d| >= beta uses |d| - 0.5 beta.
  Tensor p = Tensor::from_vector({0.1, -0.3, 2.0, -4.0, 0.5, 1.5}, {2, 3}, DType::F64);
  Tensor t = Tensor::zeros({2, 3}, DType::F64);
  const double beta = 1.0;
  double ref = 0;
  for (double d : p.to_vector()) ref += std::abs(d) < beta ? 0.5 * d * d / beta : std::abs(d) - 0.5 * beta;
  EXPECT_NEAR(smooth_l1_loss(p, t, beta).item(), ref / 6, 1e-15);
  // beta = 0.5 with a wider spread, and beta = 0 (plain L1).
  double ref_half = 0, ref_l1 = 0;
  for (double d : p.to_vector()) {
    ref_half += std::abs(d) < 0.5 ? d * d : std::abs(d) - 0.25;
    ref_l1 += std::abs(d);
  }
  EXPECT_NEAR(smooth_l1_loss(p, t, 0.5).item(), ref_half / 6, 1e-15);
  EXPECT_NEAR(smooth_l1_loss(p, t, 0.0).item(), ref_l1 / 6, 1e-15);
  // Gradients on both sides of beta (inputs kept away from the kink at |d| = beta).
  Tensor a = Tensor::from_vector({0.1, -0.3, 2.0, -4.0, 0.45, 1.5}, {2, 3}, DType::F64);
  a.set_requires_grad();
  Tensor b = leaf({2, 3}, 3, -0.05, 0.05);
  EXPECT_TRUE(gradcheck([&] { return smooth_l1_loss(a, b); }, {a, b}));
  EXPECT_TRUE(gradcheck([&] { return smooth_l1_loss(a, b, 0.2); }, {a, b}));
  EXPECT_TRUE(gradcheck([&] { return smooth_l1_loss(a, b, 0.0); }, {a, b}));
}

TEST(Loss, CosineSimilarity) {
  Tensor a = leaf({3, 4}, 4), b = leaf({3, 4}, 5);
  EXPECT_TRUE(gradcheck([&] { return cosine_similarity(a, b); }, {a, b}));
  EXPECT_TRUE(gradcheck([&] { return cosine_similarity(a, b, 0); }, {a, b}));
  Tensor a3 = leaf({2, 3, 4}, 6), b3 = leaf({2, 3, 4}, 7);
  EXPECT_TRUE(gradcheck([&] { return cosine_similarity(a3, b3, 1); }, {a3, b3}));
  EXPECT_TRUE(
      gradcheck([&] { return cosine_similarity(a3.transpose(0, 2), b3.transpose(0, 2), -1); }, {a3, b3}));

  Tensor y = cosine_similarity(a3, b3, 1);
  EXPECT_EQ(y.shape(), (Shape{2, 4}));
  for (int64_t i = 0; i < 2; ++i)
    for (int64_t k = 0; k < 4; ++k) {
      double ab = 0, aa = 0, bb = 0;
      for (int64_t j = 0; j < 3; ++j) {
        double x = a3.at({i, j, k}), z = b3.at({i, j, k});
        ab += x * z, aa += x * x, bb += z * z;
      }
      EXPECT_NEAR(y.at({i, k}), ab / std::max(std::sqrt(aa) * std::sqrt(bb), 1e-8), 1e-14);
    }
  // A zero vector: the denominator is clamped to eps, giving 0 instead of NaN, with finite gradients.
  Tensor z = Tensor::zeros({1, 4}, DType::F64);
  z.set_requires_grad();
  Tensor c = leaf({1, 4}, 8);
  EXPECT_EQ(cosine_similarity(z, c).item(), 0.0);
  EXPECT_TRUE(gradcheck([&] { return cosine_similarity(z, c, -1, 0.5); }, {c}));
  // Float32 agrees with float64.
  Tensor y32 = cosine_similarity(a3.to(DType::F32), b3.to(DType::F32), 1);
  std::vector<double> v64 = y.to_vector(), v32 = y32.to_vector();
  for (size_t i = 0; i < v64.size(); ++i) EXPECT_NEAR(v32[i], v64[i], 1e-6);
}

TEST(Loss, MaskedMean) {
  Tensor x = leaf({2, 3, 4}, 9);
  Tensor mask = Tensor::from_vector({1, 0, 1, 1}, {4}, DType::F64);  // broadcast over (2,3)
  Tensor mask_full = Tensor::from_vector({1, 0, 0, 1, 1, 0}, {2, 3, 1}, DType::F64);
  EXPECT_TRUE(gradcheck([&] { return masked_mean(x, mask); }, {x}));
  EXPECT_TRUE(gradcheck([&] { return masked_mean(x, mask_full); }, {x}));
  EXPECT_TRUE(gradcheck([&] { return masked_mean(x.transpose(0, 1), mask_full.transpose(0, 1)); }, {x}));
  // The mask receives no gradient even when it requires one.
  Tensor mreq = leaf({4}, 10, 0.0, 1.0);
  masked_mean(x, mreq).backward();
  EXPECT_FALSE(mreq.grad().defined());
  x.clear_grad();

  std::vector<double> xv = x.to_vector(), mv = mask_full.to_vector();
  double num = 0, den = 0;
  for (int64_t i = 0; i < 2; ++i)
    for (int64_t j = 0; j < 3; ++j)
      for (int64_t k = 0; k < 4; ++k) num += xv[(i * 3 + j) * 4 + k] * mv[i * 3 + j], den += mv[i * 3 + j];
  EXPECT_NEAR(masked_mean(x, mask_full).item(), num / den, 1e-14);
  // An all-zero mask divides by 1e-12 instead of 0.
  EXPECT_EQ(masked_mean(x, Tensor::zeros({4}, DType::F64)).item(), 0.0);
  // A float32 mask on float64 data is accepted.
  EXPECT_NEAR(masked_mean(x, mask_full.to(DType::F32)).item(), num / den, 1e-14);
}

TEST(Loss, LargeFloat32SumsAreDeterministicAndAccurate) {
  Rng rng(11);
  Tensor p = Tensor::randn({300, 257}, rng), t = Tensor::randn({300, 257}, rng);
  double a = mse_loss(p, t).item(), b = mse_loss(p, t).item();
  EXPECT_EQ(a, b);
  std::vector<double> pv = p.to_vector(), tv = t.to_vector();
  double ref = 0;
  for (size_t i = 0; i < pv.size(); ++i) ref += (pv[i] - tv[i]) * (pv[i] - tv[i]);
  EXPECT_NEAR(a, ref / pv.size(), 1e-6 * ref / pv.size());
  // Gradient of the float32 path.
  p.set_requires_grad(), t.set_requires_grad();
  mse_loss(p, t).backward();
  std::vector<double> gp = p.grad().to_vector(), gt = t.grad().to_vector();
  for (size_t i = 0; i < pv.size(); i += 997) {
    EXPECT_NEAR(gp[i], 2 * (pv[i] - tv[i]) / pv.size(), 1e-9);
    EXPECT_NEAR(gt[i], -2 * (pv[i] - tv[i]) / pv.size(), 1e-9);
  }
}

TEST(Loss, ErrorsNameOpAndShapes) {
  Tensor a = Tensor::zeros({2, 3}), b = Tensor::zeros({3, 2});
  expect_throw_containing([&] { mse_loss(a, b); }, {"mse_loss", "(2,3)", "(3,2)"});
  expect_throw_containing([&] { smooth_l1_loss(a, Tensor::zeros({6})); },
                          {"smooth_l1_loss", "(2,3)", "(6,)"});
  expect_throw_containing([&] { smooth_l1_loss(a, a, -1.0); }, {"smooth_l1_loss", "beta"});
  expect_throw_containing([&] { cosine_similarity(a, b); }, {"cosine_similarity", "(2,3)", "(3,2)"});
  expect_throw_containing([&] { cosine_similarity(a, a, 2); }, {"cosine_similarity", "dim 2"});
  expect_throw_containing([&] { masked_mean(a, Tensor::zeros({2})); }, {"masked_mean", "(2,)", "(2,3)"});
  expect_throw_containing(
      [&] {
        masked_mean(a, Tensor::zeros({4, 2, 3}));
      },
      {"masked_mean", "(4,2,3)", "(2,3)"});
  expect_throw_containing([&] { mse_loss(a, Tensor::zeros({2, 3}, DType::F64)); }, {"mse_loss"});
}
