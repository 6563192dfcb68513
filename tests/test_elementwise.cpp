#include <gtest/gtest.h>

#include "core/ops/elementwise.h"
#include "gradcheck.h"

using namespace wm;
using wm::testing::gradcheck;
using wm::testing::leaf;

TEST(Elementwise, UnaryGradients) {
  Tensor x = leaf({2, 3}, 1);
  Tensor pos = leaf({2, 3}, 2, 0.5, 2.0);
  EXPECT_TRUE(gradcheck([&] { return neg(x); }, {x}));
  EXPECT_TRUE(gradcheck([&] { return exp(x); }, {x}));
  EXPECT_TRUE(gradcheck([&] { return log(pos); }, {pos}));
  EXPECT_TRUE(gradcheck([&] { return sqrt(pos); }, {pos}));
  EXPECT_TRUE(gradcheck([&] { return abs(x); }, {x}));
  EXPECT_TRUE(gradcheck([&] { return pow(pos, 2.5); }, {pos}));
  EXPECT_TRUE(gradcheck([&] { return square(x); }, {x}));
  EXPECT_TRUE(gradcheck([&] { return tanh(x); }, {x}));
  EXPECT_TRUE(gradcheck([&] { return sigmoid(x); }, {x}));
  EXPECT_TRUE(gradcheck([&] { return relu(x); }, {x}));
  EXPECT_TRUE(gradcheck([&] { return gelu(x); }, {x}));
  EXPECT_TRUE(gradcheck([&] { return clamp(x, -0.5, 0.5); }, {x}));
  EXPECT_TRUE(gradcheck([&] { return 3.0 * x + 1.0; }, {x}));
  EXPECT_TRUE(gradcheck([&] { return 2.0 / pos - 1.0; }, {pos}));
}

TEST(Elementwise, BinaryGradientsWithBroadcasting) {
  Tensor a = leaf({2, 3, 4}, 3), b = leaf({3, 1}, 4), c = leaf({4}, 5, 0.5, 2.0);
  EXPECT_TRUE(gradcheck([&] { return add(a, b); }, {a, b}));
  EXPECT_TRUE(gradcheck([&] { return sub(b, a); }, {a, b}));
  EXPECT_TRUE(gradcheck([&] { return mul(a, b); }, {a, b}));
  EXPECT_TRUE(gradcheck([&] { return div(a, c); }, {a, c}));
  EXPECT_TRUE(gradcheck([&] { return div(c, b); }, {b, c}));
  EXPECT_TRUE(gradcheck([&] { return maximum(a, b); }, {a, b}));
  EXPECT_TRUE(gradcheck([&] { return minimum(a, c); }, {a, c}));
  // The same tensor on both sides: its two contributions must add up.
  EXPECT_TRUE(gradcheck([&] { return mul(a, a); }, {a}));
}

TEST(Elementwise, WhereAndMaskedFill) {
  Tensor a = leaf({2, 3}, 6), b = leaf({3}, 7);
  Tensor cond = Tensor::from_vector({1, 0, 1, 0, 0, 1}, {2, 3}, DType::F64);
  EXPECT_TRUE(gradcheck([&] { return where(cond, a, b); }, {a, b}));
  Tensor mask = Tensor::from_vector({0, 1, 0}, {3}, DType::F64);
  Tensor y = masked_fill(a.detach(), mask, -7.0);
  std::vector<double> av = a.to_vector(), yv = y.to_vector();
  for (int i = 0; i < 6; ++i) EXPECT_EQ(yv[i], i % 3 == 1 ? -7.0 : av[i]);
  EXPECT_TRUE(gradcheck([&] { return masked_fill(a, mask, 2.0); }, {a}));
}

TEST(Elementwise, BroadcastValuesMatchNumpy) {
  Tensor a = Tensor::from_vector({1, 2, 3}, {3, 1});
  Tensor b = Tensor::from_vector({10, 20}, {2});
  Tensor c = add(a, b);
  EXPECT_EQ(c.shape(), (Shape{3, 2}));
  EXPECT_EQ(c.to_vector(), (std::vector<double>{11, 21, 12, 22, 13, 23}));
  // Non-contiguous operand (a transposed view) takes the strided path.
  Tensor m = Tensor::from_vector({1, 2, 3, 4, 5, 6}, {2, 3});
  Tensor s = add(m.transpose(0, 1), Tensor::from_vector({100, 200}, {2}));
  EXPECT_EQ(s.to_vector(), (std::vector<double>{101, 204, 102, 205, 103, 206}));
}

TEST(Elementwise, ShapeMismatchNamesOpAndShapes) {
  Tensor a = Tensor::zeros({2, 3}), b = Tensor::zeros({4});
  try {
    add(a, b);
    FAIL() << "expected an exception";
  } catch (const std::invalid_argument& e) {
    std::string m = e.what();
    EXPECT_NE(m.find("add"), std::string::npos) << m;
    EXPECT_NE(m.find("(2,3)"), std::string::npos) << m;
    EXPECT_NE(m.find("(4,)"), std::string::npos) << m;
  }
  EXPECT_THROW(mul(Tensor::zeros({2}), Tensor::zeros({2}, DType::F64)), std::invalid_argument);
}

TEST(Elementwise, Float32FastMathMatchesLibm) {
  // The vectorized float exp/erf/tanh must stay within a few ulp of libm over a wide range.
  std::vector<float> xs;
  for (float v = -20.f; v <= 20.f; v += 0.01f) xs.push_back(v);
  Tensor x = Tensor::from_floats(xs, {int64_t(xs.size())});
  std::vector<float> e = exp(x).to_floats(), g = gelu(x).to_floats(), t = tanh(x).to_floats();
  for (size_t i = 0; i < xs.size(); ++i) {
    double xv = xs[i];
    EXPECT_NEAR(e[i], std::exp(xv), 4e-7 * std::exp(xv) + 1e-30) << xv;
    double gr = 0.5 * xv * (1 + std::erf(xv / std::sqrt(2.0)));
    EXPECT_NEAR(g[i], gr, 1e-6 * std::max(1.0, std::abs(gr))) << xv;
    EXPECT_NEAR(t[i], std::tanh(xv), 1e-6) << xv;
  }
}
