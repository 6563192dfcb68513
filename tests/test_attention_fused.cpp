// self_attention_qkv against the unfused path (views of the projection into scaled_dot_product_attention).
#include <gtest/gtest.h>

#include "core/ops/attention.h"
#include "core/ops/elementwise.h"
#include "core/ops/reduce.h"
#include "gradcheck.h"

using namespace wm;
using wm::testing::gradcheck;
using wm::testing::leaf;

namespace {
Tensor unfused(const Tensor& qkv, int heads, bool causal, const Tensor& mask) {
  int64_t B = qkv.size(0), T = qkv.size(1), D = qkv.size(2) / 3;
  Tensor p = qkv.view({B, T, 3, heads, D / heads}).permute({2, 0, 3, 1, 4});
  Tensor a = scaled_dot_product_attention(p.select(0, 0), p.select(0, 1), p.select(0, 2), causal, mask);
  return a.permute({0, 2, 1, 3}).reshape({B, T, D});
}
}  // namespace

TEST(SelfAttentionQKV, GradientsAndMasks) {
  Tensor qkv = leaf({2, 4, 3 * 6}, 1);
  EXPECT_TRUE(gradcheck([&] { return self_attention_qkv(qkv, 2); }, {qkv}));
  EXPECT_TRUE(gradcheck([&] { return self_attention_qkv(qkv, 3, true); }, {qkv}));
  Tensor mask = Tensor::from_vector({0, 0, 1, 0, 0, 1, 1, 1}, {2, 4}, DType::F64);
  EXPECT_TRUE(gradcheck([&] { return self_attention_qkv(qkv, 2, true, mask); }, {qkv}));
}

TEST(SelfAttentionQKV, MatchesUnfusedForwardAndBackward) {
  Rng rng(3);
  for (bool causal : {false, true}) {
    Tensor x = Tensor::randn({5, 11, 3 * 256}, rng);
    Tensor a = x.clone().detach().set_requires_grad(), b = x.clone().detach().set_requires_grad();
    Tensor probe = Tensor::randn({5, 11, 256}, rng);
    Tensor ya = self_attention_qkv(a, 8, causal), yb = unfused(b, 8, causal, Tensor());
    std::vector<double> va = ya.to_vector(), vb = yb.to_vector();
    for (size_t i = 0; i < va.size(); ++i) ASSERT_NEAR(va[i], vb[i], 1e-5);
    sum(mul(ya, probe)).backward();
    sum(mul(yb, probe)).backward();
    std::vector<double> ga = a.grad().to_vector(), gb = b.grad().to_vector();
    for (size_t i = 0; i < ga.size(); ++i) ASSERT_NEAR(ga[i], gb[i], 1e-5);
  }
}

TEST(SelfAttentionQKV, RejectsBadShapes) {
  EXPECT_THROW(self_attention_qkv(Tensor::zeros({2, 3, 10}), 2), std::invalid_argument);
  EXPECT_THROW(self_attention_qkv(Tensor::zeros({2, 3, 12}), 2, false, Tensor::zeros({2, 4})),
               std::invalid_argument);
}
