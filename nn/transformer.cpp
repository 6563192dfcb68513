#include "nn/transformer.h"

#include "core/ops/attention.h"
#include "core/ops/elementwise.h"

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
  return add(h, ff2->forward(gelu(ff1->forward(norm2->forward(h)))));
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

}  // namespace wm::nn
