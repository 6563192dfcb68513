#pragma once
// Basic layers. Initializations follow PyTorch's defaults so that training recipes transfer.
#include <memory>
#include <vector>

#include "core/rng.h"
#include "nn/module.h"

namespace wm::nn {

class Linear : public Module {
 public:
  // weight (out,in) and bias (out) ~ U(-1/sqrt(in), 1/sqrt(in)), as torch.nn.Linear.
  Linear(int64_t in_features, int64_t out_features, Rng& rng, bool bias = true);
  Tensor forward(const Tensor& x) const;  // x (...,in) -> (...,out)
  int64_t in_features, out_features;
  Tensor weight, bias;
};

class LayerNorm : public Module {
 public:
  explicit LayerNorm(int64_t features, double eps = 1e-5, bool affine = true);
  Tensor forward(const Tensor& x) const;  // x (...,C)
  double eps;
  Tensor weight, bias;
};

class GroupNorm : public Module {
 public:
  GroupNorm(int groups, int64_t channels, double eps = 1e-5, bool affine = true);
  Tensor forward(const Tensor& x) const;  // x (N,C,*)
  // gelu(forward(x)) as one fused op (core/ops/group_norm.h): same values, less memory traffic.
  Tensor forward_gelu(const Tensor& x) const;
  int groups;
  double eps;
  Tensor weight, bias;
};

class Conv2d : public Module {
 public:
  // weight (out, in/groups, k, k) and bias ~ U(-1/sqrt(fan_in), 1/sqrt(fan_in)), as torch.nn.Conv2d.
  Conv2d(int64_t in_channels, int64_t out_channels, int kernel, Rng& rng, int stride = 1, int padding = 0,
         int groups = 1, bool bias = true);
  Tensor forward(const Tensor& x) const;  // x (N,C_in,H,W) -> (N,C_out,H',W')
  int stride, padding, groups;
  Tensor weight, bias;
};

class GELU : public Module {
 public:
  Tensor forward(const Tensor& x) const;
};

// Linear layers with GELU between them (none after the last): dims {in, hidden..., out}.
class MLP : public Module {
 public:
  MLP(const std::vector<int64_t>& dims, Rng& rng);
  Tensor forward(const Tensor& x) const;
  std::vector<std::shared_ptr<Linear>> layers;
};

// Learned positional embedding (1, max_len, d) ~ N(0, 0.02²), added to the first T positions.
class PositionalEmbedding : public Module {
 public:
  PositionalEmbedding(int64_t max_len, int64_t dim, Rng& rng);
  Tensor forward(const Tensor& x) const;  // x (B,T,D) with T <= max_len
  Tensor weight;
};

}  // namespace wm::nn
