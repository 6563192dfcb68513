// The Transformer encoder against PyTorch's own nn.TransformerEncoder on the same float64 weights:
// forward output, input gradient and parameter gradients.
#include <gtest/gtest.h>

#include <cstdlib>
#include <filesystem>

#include "core/autograd.h"
#include "core/ops/elementwise.h"
#include "core/ops/reduce.h"
#include "core/safetensors.h"
#include "nn/transformer.h"

using namespace wm;
using namespace wm::nn;

namespace {
bool torch_available() { return std::system("/usr/bin/python3 -c 'import torch' >/dev/null 2>&1") == 0; }

void expect_close(const Tensor& a, const Tensor& b, double tol, const std::string& what) {
  ASSERT_EQ(a.shape(), b.shape()) << what;
  std::vector<double> x = a.to_vector(), y = b.to_vector();
  double worst = 0;
  for (size_t i = 0; i < x.size(); ++i)
    worst = std::max(worst, std::abs(x[i] - y[i]) / (1e-6 + std::abs(y[i])));
  EXPECT_LT(worst, tol) << what;
}
}  // namespace

class TorchTransformer : public ::testing::TestWithParam<bool> {};

TEST_P(TorchTransformer, MatchesTorchForwardAndBackward) {
  if (!torch_available()) GTEST_SKIP() << "python3-torch is not installed (scripts/test.sh installs it)";
  bool causal = GetParam();
  Rng rng(21);
  TransformerConfig cfg{32, 4, 48, 2, causal};
  TransformerEncoder enc(cfg, rng);
  enc.to(DType::F64);
  {
    // Non-trivial norm parameters, so a transposed gamma/beta would show.
    NoGradGuard ng;
    for (auto& nt : enc.named_parameters())
      if (nt.name.find("norm") != std::string::npos)
        nt.tensor.copy_(Tensor::randn(nt.tensor.shape(), rng, DType::F64));
  }
  Tensor x = Tensor::randn({3, 5, 32}, rng, DType::F64).set_requires_grad();
  Tensor probe = Tensor::randn({3, 5, 32}, rng, DType::F64);

  auto dir = std::filesystem::temp_directory_path();
  std::string in = (dir / "wmvs_torch_in.safetensors").string(),
              out = (dir / "wmvs_torch_out.safetensors").string();
  std::vector<NamedTensor> tensors = enc.named_parameters();
  tensors.push_back({"input", x});
  tensors.push_back({"probe", probe});
  save_safetensors(in, tensors);
  std::string cmd = std::string("cd ") + WMVS_SOURCE_DIR +
                    "/tests/torch_reference && /usr/bin/python3 transformer_ref.py " + in + " " + out +
                    " 2 4 48 " + (causal ? "1" : "0");
  ASSERT_EQ(std::system(cmd.c_str()), 0) << cmd;
  SafetensorsFile ref = load_safetensors(out);

  Tensor y = enc.forward(x);
  sum(mul(y, probe)).backward();
  expect_close(y, ref.get("output"), 1e-9, "output");
  expect_close(x.grad(), ref.get("grad_input"), 1e-8, "input gradient");
  expect_close(enc.layers[1]->attn->qkv->weight.grad(), ref.get("grad.layers.1.self_attn.in_proj_weight"),
               1e-8, "qkv weight gradient");
  expect_close(enc.layers[0]->ff1->bias.grad(), ref.get("grad.layers.0.linear1.bias"), 1e-8,
               "ff1 bias gradient");
  expect_close(enc.layers[0]->norm1->weight.grad(), ref.get("grad.layers.0.norm1.weight"), 1e-8,
               "norm1 gradient");
  std::filesystem::remove(in);
  std::filesystem::remove(out);
}

INSTANTIATE_TEST_SUITE_P(CausalAndNot, TorchTransformer, ::testing::Values(false, true));
