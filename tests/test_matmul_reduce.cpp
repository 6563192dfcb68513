#include <gtest/gtest.h>

#include "core/ops/elementwise.h"
#include "core/ops/matmul.h"
#include "core/ops/reduce.h"
#include "core/ops/shape_ops.h"
#include "gradcheck.h"

using namespace wm;
using wm::testing::gradcheck;
using wm::testing::leaf;

TEST(Matmul, Gradients2dBatchedAndBroadcast) {
  Tensor a = leaf({3, 4}, 1), b = leaf({4, 5}, 2);
  EXPECT_TRUE(gradcheck([&] { return matmul(a, b); }, {a, b}));
  Tensor ab = leaf({2, 3, 4}, 3), bb = leaf({2, 4, 2}, 4);
  EXPECT_TRUE(gradcheck([&] { return matmul(ab, bb); }, {ab, bb}));
  // (2,3,4) · (4,5): the 2-d operand broadcasts over the batch and its gradient sums over it.
  EXPECT_TRUE(gradcheck([&] { return matmul(ab, b); }, {ab, b}));
  // Transposed views go through the strided GEMM path.
  Tensor c = leaf({5, 3}, 5);
  EXPECT_TRUE(gradcheck([&] { return matmul(c.transpose(0, 1), b.transpose(0, 1)); }, {c, b}));
}

TEST(Matmul, ValuesMatchNaiveProduct) {
  Rng rng(7);
  Tensor a = Tensor::randn({2, 5, 7}, rng), b = Tensor::randn({2, 7, 3}, rng);
  Tensor c = matmul(a, b);
  for (int n = 0; n < 2; ++n)
    for (int i = 0; i < 5; ++i)
      for (int j = 0; j < 3; ++j) {
        double ref = 0;
        for (int k = 0; k < 7; ++k) ref += a.at({n, i, k}) * b.at({n, k, j});
        EXPECT_NEAR(c.at({n, i, j}), ref, 1e-5);
      }
}

TEST(Matmul, ShapeErrorsNameBothShapes) {
  try {
    matmul(Tensor::zeros({2, 3}), Tensor::zeros({4, 5}));
    FAIL();
  } catch (const std::invalid_argument& e) {
    std::string m = e.what();
    EXPECT_NE(m.find("matmul"), std::string::npos);
    EXPECT_NE(m.find("(2,3)"), std::string::npos) << m;
    EXPECT_NE(m.find("(4,5)"), std::string::npos) << m;
  }
  EXPECT_THROW(linear(Tensor::zeros({2, 3}), Tensor::zeros({4, 5}), Tensor()), std::invalid_argument);
  EXPECT_THROW(linear(Tensor::zeros({2, 5}), Tensor::zeros({4, 5}), Tensor::zeros({3})),
               std::invalid_argument);
}

TEST(Linear, GradientsWithAndWithoutBias) {
  Tensor x = leaf({2, 3, 4}, 11), w = leaf({5, 4}, 12), b = leaf({5}, 13);
  EXPECT_TRUE(gradcheck([&] { return linear(x, w, b); }, {x, w, b}));
  EXPECT_TRUE(gradcheck([&] { return linear(x, w, Tensor()); }, {x, w}));
  // Non-contiguous input.
  Tensor xt = leaf({4, 3}, 14);
  EXPECT_TRUE(gradcheck([&] { return linear(xt.transpose(0, 1), w, b); }, {xt, w, b}));
}

TEST(Linear, MatchesMatmulPlusBias) {
  Rng rng(3);
  Tensor x = Tensor::randn({7, 33}, rng), w = Tensor::randn({65, 33}, rng), b = Tensor::randn({65}, rng);
  std::vector<double> y = linear(x, w, b).to_vector(), r = add(matmul(x, w.transpose(0, 1)), b).to_vector();
  for (size_t i = 0; i < y.size(); ++i) EXPECT_NEAR(y[i], r[i], 1e-4);
}

// The bias gradient is summed while the weight-gradient GEMM packs gᵀ; at sizes that take the threaded path
// (and with rows spanning several K blocks) it must equal the plain in-order column sums of g bit for bit,
// both into a fresh gradient and accumulated onto an existing one.
TEST(Linear, BiasGradientIsTheInOrderColumnSum) {
  for (int64_t rows : {37, 1100}) {
    Rng rng{static_cast<uint64_t>(rows)};
    Tensor x = Tensor::randn({rows, 96}, rng).set_requires_grad(true);
    Tensor w = Tensor::randn({80, 96}, rng).set_requires_grad(true);
    Tensor b = Tensor::randn({80}, rng).set_requires_grad(true);
    Tensor g = Tensor::randn({rows, 80}, rng);
    std::vector<double> gv = g.to_vector();
    for (int pass = 0; pass < 2; ++pass) {  // the second pass accumulates onto the first one's gradient
      std::vector<double> before = pass == 0 ? std::vector<double>(80, 0.0) : b.grad().to_vector();
      sum(mul(linear(x, w, b), g)).backward();
      std::vector<double> db = b.grad().to_vector();
      for (int64_t c = 0; c < 80; ++c) {
        float acc = float(before[size_t(c)]);
        for (int64_t i = 0; i < rows; ++i) acc += float(gv[size_t(i * 80 + c)]);
        EXPECT_EQ(db[size_t(c)], double(acc)) << "rows " << rows << " pass " << pass << " column " << c;
      }
    }
  }
}

TEST(Reduce, SumMeanMaxGradients) {
  Tensor x = leaf({2, 3, 4}, 21);
  EXPECT_TRUE(gradcheck([&] { return sum(x); }, {x}));
  EXPECT_TRUE(gradcheck([&] { return mean(x); }, {x}));
  EXPECT_TRUE(gradcheck([&] { return sum(x, {1}); }, {x}));
  EXPECT_TRUE(gradcheck([&] { return sum(x, {0, 2}, true); }, {x}));
  EXPECT_TRUE(gradcheck([&] { return mean(x, {-1}); }, {x}));
  EXPECT_TRUE(gradcheck([&] { return max(x, 1); }, {x}));
  EXPECT_TRUE(gradcheck([&] { return max(x, 0, true); }, {x}));
  EXPECT_TRUE(gradcheck([&] { return max(x); }, {x}));
}

TEST(Reduce, Values) {
  Tensor x = Tensor::from_vector({1, 5, 3, 4, 2, 6}, {2, 3});
  EXPECT_EQ(sum(x, {0}).to_vector(), (std::vector<double>{5, 7, 9}));
  EXPECT_EQ(mean(x, {1}).to_vector(), (std::vector<double>{3, 4}));
  EXPECT_EQ(max(x, 1).to_vector(), (std::vector<double>{5, 6}));
  EXPECT_EQ(sum(x, {1}, true).shape(), (Shape{2, 1}));
  EXPECT_DOUBLE_EQ(sum(x).item(), 21);
  EXPECT_DOUBLE_EQ(max(x).item(), 6);
}

TEST(ShapeOps, ConcatStackIndexSelectGatherGradients) {
  Tensor a = leaf({2, 3}, 31), b = leaf({2, 2}, 32), c = leaf({2, 3}, 33);
  EXPECT_TRUE(gradcheck([&] { return concat({a, b}, 1); }, {a, b}));
  EXPECT_TRUE(gradcheck([&] { return stack({a, c}, 0); }, {a, c}));
  EXPECT_TRUE(gradcheck([&] { return stack({a, c}, 2); }, {a, c}));
  EXPECT_TRUE(gradcheck([&] { return index_select(a, 1, Index({2, 0, 2})); }, {a}));
  Index idx(Shape{2, 2}, {1, 0, 2, 2});
  EXPECT_TRUE(gradcheck([&] { return gather(a, 1, idx); }, {a}));
}

TEST(ShapeOps, Values) {
  Tensor a = Tensor::from_vector({1, 2, 3, 4, 5, 6}, {2, 3});
  EXPECT_EQ(concat({a, a}, 0).shape(), (Shape{4, 3}));
  EXPECT_EQ(index_select(a, 1, Index({2, 0})).to_vector(), (std::vector<double>{3, 1, 6, 4}));
  EXPECT_EQ(gather(a, 1, Index(Shape{2, 1}, {2, 0})).to_vector(), (std::vector<double>{3, 4}));
  EXPECT_EQ(stack({a, a}, 1).shape(), (Shape{2, 2, 3}));
  EXPECT_THROW(index_select(a, 1, Index({3})), std::invalid_argument);
  EXPECT_THROW(concat({a, Tensor::zeros({3, 3})}, 1), std::invalid_argument);
}
