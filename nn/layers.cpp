#include "nn/layers.h"

#include <cmath>

#include "core/ops/conv.h"
#include "core/ops/elementwise.h"
#include "core/ops/group_norm.h"
#include "core/ops/layer_norm.h"
#include "core/ops/matmul.h"

namespace wm::nn {

Linear::Linear(int64_t in, int64_t out, Rng& rng, bool with_bias) : in_features(in), out_features(out) {
  double bound = 1.0 / std::sqrt(double(in));
  weight = register_parameter("weight", Tensor::uniform({out, in}, rng, -bound, bound));
  if (with_bias) bias = register_parameter("bias", Tensor::uniform({out}, rng, -bound, bound));
}

Tensor Linear::forward(const Tensor& x) const { return linear(x, weight, bias); }

LayerNorm::LayerNorm(int64_t features, double eps_, bool affine) : eps(eps_) {
  if (affine) {
    weight = register_parameter("weight", Tensor::ones({features}));
    bias = register_parameter("bias", Tensor::zeros({features}));
  }
}

Tensor LayerNorm::forward(const Tensor& x) const { return layer_norm(x, weight, bias, eps); }

GroupNorm::GroupNorm(int groups_, int64_t channels, double eps_, bool affine) : groups(groups_), eps(eps_) {
  if (groups <= 0 || channels % groups != 0)
    throw std::invalid_argument("GroupNorm: " + std::to_string(channels) + " channels not divisible into " +
                                std::to_string(groups) + " groups");
  if (affine) {
    weight = register_parameter("weight", Tensor::ones({channels}));
    bias = register_parameter("bias", Tensor::zeros({channels}));
  }
}

Tensor GroupNorm::forward(const Tensor& x) const { return group_norm(x, groups, weight, bias, eps); }
Tensor GroupNorm::forward_gelu(const Tensor& x) const {
  return group_norm_gelu(x, groups, weight, bias, eps);
}

Conv2d::Conv2d(int64_t in, int64_t out, int kernel, Rng& rng, int stride_, int padding_, int groups_,
               bool with_bias)
    : stride(stride_), padding(padding_), groups(groups_) {
  if (groups <= 0 || in % groups != 0 || out % groups != 0)
    throw std::invalid_argument("Conv2d: channels " + std::to_string(in) + "->" + std::to_string(out) +
                                " not divisible by groups " + std::to_string(groups));
  double fan_in = double(in / groups) * kernel * kernel;
  double bound = 1.0 / std::sqrt(fan_in);
  weight =
      register_parameter("weight", Tensor::uniform({out, in / groups, kernel, kernel}, rng, -bound, bound));
  if (with_bias) bias = register_parameter("bias", Tensor::uniform({out}, rng, -bound, bound));
}

Tensor Conv2d::forward(const Tensor& x) const { return conv2d(x, weight, bias, stride, padding, groups); }

Tensor GELU::forward(const Tensor& x) const { return gelu(x); }

MLP::MLP(const std::vector<int64_t>& dims, Rng& rng) {
  if (dims.size() < 2) throw std::invalid_argument("MLP: needs at least {in, out} dims");
  for (size_t i = 0; i + 1 < dims.size(); ++i)
    layers.push_back(register_module(std::to_string(i), std::make_shared<Linear>(dims[i], dims[i + 1], rng)));
}

Tensor MLP::forward(const Tensor& x) const {
  Tensor h = x;
  for (size_t i = 0; i < layers.size(); ++i) {
    h = layers[i]->forward(h);
    if (i + 1 < layers.size()) h = gelu(h);
  }
  return h;
}

PositionalEmbedding::PositionalEmbedding(int64_t max_len, int64_t dim, Rng& rng) {
  weight = register_parameter("weight", Tensor::randn({1, max_len, dim}, rng, DType::F32, 0.02));
}

Tensor PositionalEmbedding::forward(const Tensor& x) const {
  if (x.dim() != 3 || x.size(2) != weight.size(2) || x.size(1) > weight.size(1))
    throw std::invalid_argument("PositionalEmbedding: input " + x.shape().str() + " does not fit table " +
                                weight.shape().str());
  return add(x, weight.narrow(1, 0, x.size(1)));
}

}  // namespace wm::nn
