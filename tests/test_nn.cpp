#include <gtest/gtest.h>

#include <cstdio>
#include <filesystem>

#include "core/ops/elementwise.h"
#include "core/ops/reduce.h"
#include "gradcheck.h"
#include "nn/layers.h"
#include "nn/transformer.h"

using namespace wm;
using namespace wm::nn;
using wm::testing::gradcheck;
using wm::testing::leaf;

namespace {
// Module parameters as gradcheck inputs (the module must already be float64).
std::vector<Tensor> params_of(const Module& m) { return m.parameters(); }
std::vector<Tensor> with(std::vector<Tensor> a, const Tensor& b) {
  a.push_back(b);
  return a;
}
}  // namespace

TEST(Modules, LinearMlpAndPositionalGradients) {
  Rng rng(1);
  Linear lin(4, 3, rng);
  lin.to(DType::F64);
  Tensor x = leaf({2, 4}, 2);
  EXPECT_TRUE(gradcheck([&] { return lin.forward(x); }, with(params_of(lin), x)));
  MLP mlp({4, 5, 2}, rng);
  mlp.to(DType::F64);
  EXPECT_TRUE(gradcheck([&] { return mlp.forward(x); }, with(params_of(mlp), x)));
  PositionalEmbedding pos(5, 4, rng);
  pos.to(DType::F64);
  Tensor s = leaf({2, 3, 4}, 3);
  EXPECT_TRUE(gradcheck([&] { return pos.forward(s); }, with(params_of(pos), s)));
  EXPECT_THROW(pos.forward(Tensor::zeros({1, 6, 4}, DType::F64)), std::invalid_argument);
}

TEST(Modules, NormConvGeluGradients) {
  Rng rng(4);
  LayerNorm ln(5);
  ln.to(DType::F64);
  {
    // Non-trivial affine parameters so their gradients are exercised.
    NoGradGuard ng;
    ln.weight.copy_(Tensor::randn({5}, rng, DType::F64));
    ln.bias.copy_(Tensor::randn({5}, rng, DType::F64));
  }
  Tensor x = leaf({2, 3, 5}, 5);
  EXPECT_TRUE(gradcheck([&] { return ln.forward(x); }, with(params_of(ln), x)));
  GroupNorm gn(2, 4);
  gn.to(DType::F64);
  Tensor img = leaf({2, 4, 3, 3}, 6);
  EXPECT_TRUE(gradcheck([&] { return gn.forward(img); }, with(params_of(gn), img)));
  Conv2d conv(4, 6, 3, rng, 2, 1, 2);
  conv.to(DType::F64);
  EXPECT_TRUE(gradcheck([&] { return conv.forward(img); }, with(params_of(conv), img)));
  GELU act;
  EXPECT_TRUE(gradcheck([&] { return act.forward(x); }, {x}));
}

TEST(Modules, AttentionAndTransformerGradients) {
  Rng rng(7);
  MultiheadAttention mha(8, 2, rng);
  mha.to(DType::F64);
  Tensor x = leaf({2, 3, 8}, 8);
  EXPECT_TRUE(gradcheck([&] { return mha.forward(x, false); }, with(params_of(mha), x)));
  EXPECT_TRUE(gradcheck([&] { return mha.forward(x, true); }, with(params_of(mha), x)));
  TransformerConfig cfg{8, 2, 12, 2, true};
  TransformerEncoder enc(cfg, rng);
  enc.to(DType::F64);
  EXPECT_TRUE(gradcheck([&] { return enc.forward(x); }, with(params_of(enc), x)));
}

// forward_row computes only what one token reads; it must be the full stack's row, in value and in every
// gradient, for causal and bidirectional stacks, any row, and with padded keys.
TEST(Modules, TransformerRowEqualsTheSelectedRowOfTheFullStack) {
  for (bool causal : {true, false}) {
    Rng rng(causal ? 21 : 22);
    TransformerEncoder enc({8, 2, 12, 3, causal}, rng);
    enc.to(DType::F64);
    const int64_t B = 3, T = 5;
    Tensor x = leaf({B, T, 8}, 23);
    Tensor pad = Tensor::zeros({B, T}, DType::F64);
    {
      NoGradGuard ng;
      pad.narrow(0, 1, 1).narrow(1, 1, 1).fill_(1.0);  // sample 1 does not attend key 1
    }
    for (const Tensor& mask : {Tensor(), pad}) {
      for (int64_t row : {int64_t(0), int64_t(2), T - 1}) {
        Tensor w = Tensor::randn({B, 8}, rng, DType::F64);  // a loss that weighs every output element
        auto grads = [&](const Tensor& out) {
          for (Tensor& p : enc.parameters()) p.clear_grad();
          x.clear_grad();
          sum(mul(out, w)).backward();
          std::vector<std::vector<double>> g;
          for (Tensor& p : enc.parameters()) g.push_back(p.grad().to_vector());
          g.push_back(x.grad().to_vector());
          return g;
        };
        const Tensor full = enc.forward(x, mask).select(1, row);
        const Tensor part = enc.forward_row(x, row, mask);
        ASSERT_EQ(part.shape(), full.shape());
        const std::vector<double> a = full.to_vector(), b = part.to_vector();
        for (size_t i = 0; i < a.size(); ++i)
          EXPECT_NEAR(a[i], b[i], 1e-12) << "causal " << causal << " row " << row;
        const auto ga = grads(full), gb = grads(part);
        ASSERT_EQ(ga.size(), gb.size());
        for (size_t k = 0; k < ga.size(); ++k)
          for (size_t i = 0; i < ga[k].size(); ++i)
            EXPECT_NEAR(ga[k][i], gb[k][i], 1e-12)
                << "causal " << causal << " row " << row << " tensor " << k;
      }
    }
    EXPECT_TRUE(gradcheck([&] { return enc.forward_row(x, 1, pad); }, with(params_of(enc), x)));
    EXPECT_THROW(enc.forward_row(x, T), std::invalid_argument);
  }
}

TEST(Modules, CausalEncoderIgnoresTheFuture) {
  Rng rng(9);
  TransformerEncoder enc({16, 4, 32, 2, true}, rng);
  Tensor x = Tensor::randn({1, 5, 16}, rng);
  Tensor y = enc.forward(x);
  Tensor x2 = x.clone();
  {
    NoGradGuard ng;
    x2.narrow(1, 3, 2).fill_(7.0);  // change tokens 3 and 4
  }
  Tensor y2 = enc.forward(x2);
  std::vector<double> a = y.narrow(1, 0, 3).to_vector(), b = y2.narrow(1, 0, 3).to_vector();
  for (size_t i = 0; i < a.size(); ++i) EXPECT_FLOAT_EQ(a[i], b[i]);
  EXPECT_NE(y.narrow(1, 4, 1).to_vector(), y2.narrow(1, 4, 1).to_vector());
}

TEST(Modules, NamedParametersAndCounts) {
  Rng rng(10);
  TransformerEncoder enc({256, 8, 512, 8, true}, rng);
  auto named = enc.named_parameters();
  EXPECT_EQ(named.front().name, "0.norm1.weight");
  bool found = false;
  for (auto& nt : named) found |= nt.name == "7.attn.qkv.weight" && nt.tensor.shape() == Shape{768, 256};
  EXPECT_TRUE(found);
  // Same count as torch.nn.TransformerEncoder(d 256, 8 heads, FF 512) with 8 layers.
  int64_t per_layer = 4 * 256 + (768 * 256 + 768) + (256 * 256 + 256) + (512 * 256 + 512) + (256 * 512 + 256);
  EXPECT_EQ(enc.num_parameters(), 8 * per_layer);
}

TEST(Modules, StateDictRoundTripByName) {
  Rng rng(11);
  MLP a({4, 6, 3}, rng), b({4, 6, 3}, rng);
  std::string path = (std::filesystem::temp_directory_path() / "wmvs_test_mlp.safetensors").string();
  a.save(path);
  b.load(path);
  Tensor x = Tensor::randn({2, 4}, rng);
  EXPECT_EQ(a.forward(x).to_vector(), b.forward(x).to_vector());
  // A module of another shape refuses the file and names the tensor.
  MLP c({4, 7, 3}, rng);
  try {
    c.load(path);
    FAIL();
  } catch (const std::exception& e) {
    std::string m = e.what();
    EXPECT_NE(m.find("0.weight"), std::string::npos) << m;
    EXPECT_NE(m.find(path), std::string::npos) << m;
  }
  std::remove(path.c_str());
}

TEST(Modules, FreezeStopsGradients) {
  Rng rng(12);
  Linear lin(3, 2, rng);
  lin.freeze();
  Tensor x = Tensor::randn({1, 3}, rng).set_requires_grad();
  sum(lin.forward(x)).backward();
  EXPECT_FALSE(lin.weight.grad().defined());
  EXPECT_TRUE(x.grad().defined());
}
