#pragma once
// Multi-head self-attention and the pre-norm Transformer encoder (as torch.nn.TransformerEncoderLayer
// with norm_first=True, activation GELU, no dropout).
#include <memory>
#include <vector>

#include "nn/layers.h"

namespace wm::nn {

class MultiheadAttention : public Module {
 public:
  MultiheadAttention(int64_t dim, int heads, Rng& rng);
  // x (B,T,D) -> (B,T,D). key_padding_mask: undefined or (B,T), nonzero = padded key.
  Tensor forward(const Tensor& x, bool causal, const Tensor& key_padding_mask = Tensor()) const;
  // The output at token `row` only: x (B,T,D) -> (B,D) = forward(x).select(1, row). Keys and values are
  // projected for the tokens `row` attends (all, or 0..row when causal); the query, attention and output
  // projection for `row` alone.
  Tensor forward_row(const Tensor& x, int64_t row, bool causal,
                     const Tensor& key_padding_mask = Tensor()) const;
  int64_t dim;
  int heads;
  std::shared_ptr<Linear> qkv, out;  // fused q|k|v projection (3D, D), output projection (D, D)
};

struct TransformerConfig {
  int64_t dim = 256;
  int heads = 8;
  int64_t ff_dim = 512;
  int layers = 8;
  bool causal = false;
};

class TransformerEncoderLayer : public Module {
 public:
  TransformerEncoderLayer(const TransformerConfig& cfg, Rng& rng);
  // x = x + attn(norm1(x)); x = x + ff2(gelu(ff1(norm2(x))))
  Tensor forward(const Tensor& x, const Tensor& key_padding_mask = Tensor()) const;
  // x (B,T,D) -> (B,D) = forward(x).select(1, row), with the feed-forward and attention of `row` alone.
  Tensor forward_row(const Tensor& x, int64_t row, const Tensor& key_padding_mask = Tensor()) const;
  bool causal;
  std::shared_ptr<LayerNorm> norm1, norm2;
  std::shared_ptr<MultiheadAttention> attn;
  std::shared_ptr<Linear> ff1, ff2;

 private:
  Tensor with_feed_forward(const Tensor& h) const;  // h + ff2(gelu(ff1(norm2(h)))), h (…,D)
};

class TransformerEncoder : public Module {
 public:
  TransformerEncoder(const TransformerConfig& cfg, Rng& rng);
  Tensor forward(const Tensor& x, const Tensor& key_padding_mask = Tensor()) const;  // (B,T,D)
  // x (B,T,D) -> (B,D) = forward(x).select(1, row). The last layer computes only what `row` reads: the
  // world model and the policy each read one token, and the other T − 1 rows of the last layer's
  // attention output, output projection and feed-forward would be computed only to be dropped (and their
  // backward only to multiply zeros).
  Tensor forward_row(const Tensor& x, int64_t row, const Tensor& key_padding_mask = Tensor()) const;
  TransformerConfig cfg;
  std::vector<std::shared_ptr<TransformerEncoderLayer>> layers;
};

}  // namespace wm::nn
