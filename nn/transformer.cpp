#include "nn/transformer.h"

#include "core/ops/attention.h"
#include "core/ops/elementwise.h"
#include "core/ops/matmul.h"

namespace wm::nn {

MultiheadAttention::MultiheadAttention(int64_t dim_, int heads_, Rng& rng) : dim(dim_), heads(heads_) {
  if (heads <= 0 || dim % heads != 0)
    throw std::invalid_argument("MultiheadAttention: dim " + std::to_string(dim) + " not divisible by " +
                                std::to_string(heads) + " heads");
  qkv = register_module("qkv", std::make_shared<Linear>(dim, 3 * dim, rng));
  out = register_module("out", std::make_shared<Linear>(dim, dim, rng));
}

Tensor MultiheadAttention::forward(const Tensor& x, bool causal, const Tensor& key_padding_mask) const {
  if (x.dim() != 3 || x.size(2) != dim)
    throw std::invalid_argument("MultiheadAttention: expected (B,T," + std::to_string(dim) + "), got " +
                                x.shape().str());
  // q, k and v come from one fused projection; the attention kernel reads and writes them in place.
  return out->forward(self_attention_qkv(qkv->forward(x), heads, causal, key_padding_mask));
}

Tensor MultiheadAttention::forward_row(const Tensor& x, int64_t row, bool causal,
                                       const Tensor& key_padding_mask) const {
  if (x.dim() != 3 || x.size(2) != dim)
    throw std::invalid_argument("MultiheadAttention: expected (B,T," + std::to_string(dim) + "), got " +
                                x.shape().str());
  const int64_t B = x.size(0), T = x.size(1), Dh = dim / heads;
  if (row < 0 || row >= T)
    throw std::invalid_argument("MultiheadAttention::forward_row: row " + std::to_string(row) + " of " +
                                x.shape().str());
  // A causal query at `row` sees keys 0..row: those are the only keys passed, so no mask is needed.
  const int64_t keys = causal ? row + 1 : T;
  // The query of `row` alone, and keys | values of the rows it sees, from the matching rows of the fused
  // projection's weight (q | k | v, head h in columns [h·Dh, (h+1)·Dh) of each).
  auto bias_rows = [&](int64_t start, int64_t len) {
    return qkv->bias.defined() ? qkv->bias.narrow(0, start, len) : Tensor();
  };
  const Tensor q_row = linear(x.select(1, row), qkv->weight.narrow(0, 0, dim), bias_rows(0, dim));
  const Tensor kv = linear(x.narrow(1, 0, keys), qkv->weight.narrow(0, dim, 2 * dim), bias_rows(dim, 2 * dim))
                        .view({B, keys, 2, heads, Dh});
  const Tensor q = q_row.view({B, 1, heads, Dh}).permute({0, 2, 1, 3});  // (B,H,1,Dh)
  const Tensor k = kv.select(2, 0).permute({0, 2, 1, 3}), v = kv.select(2, 1).permute({0, 2, 1, 3});
  const Tensor mask = key_padding_mask.defined() ? key_padding_mask.narrow(1, 0, keys) : Tensor();
  // (B,H,1,Dh) laid out as (B,1,H,Dh): the merge of the heads is a free view.
  const Tensor o = scaled_dot_product_attention(q, k, v, false, mask);
  return out->forward(o.permute({0, 2, 1, 3}).reshape({B, dim}));  // (B,D)
}

TransformerEncoderLayer::TransformerEncoderLayer(const TransformerConfig& cfg, Rng& rng)
    : causal(cfg.causal) {
  norm1 = register_module("norm1", std::make_shared<LayerNorm>(cfg.dim));
  attn = register_module("attn", std::make_shared<MultiheadAttention>(cfg.dim, cfg.heads, rng));
  norm2 = register_module("norm2", std::make_shared<LayerNorm>(cfg.dim));
  ff1 = register_module("ff1", std::make_shared<Linear>(cfg.dim, cfg.ff_dim, rng));
  ff2 = register_module("ff2", std::make_shared<Linear>(cfg.ff_dim, cfg.dim, rng));
}

Tensor TransformerEncoderLayer::forward(const Tensor& x, const Tensor& key_padding_mask) const {
  Tensor h = add(x, attn->forward(norm1->forward(x), causal, key_padding_mask));
  return with_feed_forward(h);
}

Tensor TransformerEncoderLayer::with_feed_forward(const Tensor& h) const {
  return add(h, ff2->forward(gelu(ff1->forward(norm2->forward(h)))));
}

Tensor TransformerEncoderLayer::forward_row(const Tensor& x, int64_t row,
                                            const Tensor& key_padding_mask) const {
  Tensor h =
      add(x.select(1, row), attn->forward_row(norm1->forward(x), row, causal, key_padding_mask));  // (B,D)
  return with_feed_forward(h);
}

TransformerEncoder::TransformerEncoder(const TransformerConfig& cfg_, Rng& rng) : cfg(cfg_) {
  if (cfg.layers <= 0) throw std::invalid_argument("TransformerEncoder: layers must be positive");
  for (int i = 0; i < cfg.layers; ++i)
    layers.push_back(register_module(std::to_string(i), std::make_shared<TransformerEncoderLayer>(cfg, rng)));
}

Tensor TransformerEncoder::forward(const Tensor& x, const Tensor& key_padding_mask) const {
  Tensor h = x;
  for (auto& layer : layers) h = layer->forward(h, key_padding_mask);
  return h;
}

Tensor TransformerEncoder::forward_row(const Tensor& x, int64_t row, const Tensor& key_padding_mask) const {
  Tensor h = x;
  for (size_t i = 0; i + 1 < layers.size(); ++i) h = layers[i]->forward(h, key_padding_mask);
  return layers.back()->forward_row(h, row, key_padding_mask);
}

}  // namespace wm::nn
