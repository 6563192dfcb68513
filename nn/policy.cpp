#include "nn/policy.h"

#include <stdexcept>
#include <string>

#include "core/ops/elementwise.h"
#include "core/ops/shape_ops.h"

namespace wm::nn {

PolicyConfig PolicyConfig::tiny() {
  PolicyConfig c;
  c.latent = 8;
  c.layers = 2;
  c.heads = 2;
  c.ff = 16;
  c.history = 2;
  c.q_dim = 3;
  c.action_dim = 3;
  return c;
}

Policy::Policy(const PolicyConfig& cfg_, Rng& rng) : cfg(cfg_) {
  if (cfg.latent <= 0 || cfg.heads <= 0 || cfg.latent % cfg.heads)
    throw std::invalid_argument("Policy: latent (" + std::to_string(cfg.latent) +
                                ") must be a positive multiple of heads (" + std::to_string(cfg.heads) + ")");
  if (cfg.history < 0 || cfg.q_dim <= 0 || cfg.action_dim <= 0)
    throw std::invalid_argument("Policy: history must be >= 0, q_dim and action_dim positive");
  p_z = register_module("p_z", std::make_shared<Linear>(cfg.latent, cfg.latent, rng));
  p_g = register_module("p_g", std::make_shared<Linear>(cfg.latent, cfg.latent, rng));
  p_e = register_module("p_e", std::make_shared<Linear>(cfg.latent, cfg.latent, rng));
  p_q = register_module("p_q", std::make_shared<Linear>(cfg.q_dim, cfg.latent, rng));
  pos = register_module("pos", std::make_shared<PositionalEmbedding>(cfg.tokens(), cfg.latent, rng));
  layers = register_module("layers",
                           std::make_shared<TransformerEncoder>(
                               TransformerConfig{cfg.latent, cfg.heads, cfg.ff, cfg.layers, false}, rng));
  norm = register_module("norm", std::make_shared<LayerNorm>(cfg.latent));
  head = register_module("head", std::make_shared<Linear>(cfg.latent, cfg.action_dim, rng));
  proprio = register_module("proprio", std::make_shared<ProprioNorm>(cfg.q_dim, cfg.action_dim));
}

namespace {
Rng& scratch_rng(Rng&& rng) { return rng; }  // as WorldModel's seeded constructor
}  // namespace

Policy::Policy(const PolicyConfig& cfg_, uint64_t seed) : Policy(cfg_, scratch_rng(Rng(seed))) {}

Tensor Policy::forward(const Tensor& z, const Tensor& z_g, const Tensor& q_hist) const {
  const std::string D = std::to_string(cfg.latent);
  if (z.dim() != 2 || z.size(1) != cfg.latent || z_g.shape() != z.shape())
    throw std::invalid_argument("Policy: expected z and z_g (B," + D + "), got " + z.shape().str() + " and " +
                                z_g.shape().str());
  const int64_t B = z.size(0), H = cfg.history_tokens();
  if (q_hist.dim() != 3 || q_hist.size(0) != B || q_hist.size(1) != H || q_hist.size(2) != cfg.q_dim)
    throw std::invalid_argument("Policy: expected q_hist " + Shape({B, H, cfg.q_dim}).str() + ", got " +
                                q_hist.shape().str());
  // tokens (B, 3 + h+1, D): current, goal, difference, then the joint states oldest first.
  const Tensor tokens = concat({p_z->forward(z).unsqueeze(1), p_g->forward(z_g).unsqueeze(1),
                                p_e->forward(sub(z, z_g)).unsqueeze(1), p_q->forward(proprio->q(q_hist))},
                               1);
  const Tensor x0 = layers->forward_row(pos->forward(tokens), 0);      // token 0 of (B, 3 + h+1, D), no mask
  return proprio->action_from_unit(head->forward(norm->forward(x0)));  // (B, action_dim)
}

}  // namespace wm::nn
