#pragma once
// The WM-VS Stage 2 policy (paper §III-D, eq. "policy"): a goal-conditioned Transformer that reads the
// current latent z_t, the goal latent z_g, their difference and the joint history q_{t−h..t} and returns a
// joint velocity command. The layout mirrors the PyTorch reference's Policy (shared/anchors/torch_wmvs.py):
// tokens [P_z(z), P_g(z_g), P_e(z − z_g), P_q(q_{t−h}) … P_q(q_t)] plus a learned position table, a
// pre-norm encoder stack without a mask, LayerNorm and a linear head on the first token.
// tests/torch_reference/policy_ref.py holds the name mapping.
#include <cstdint>
#include <memory>

#include "core/rng.h"
#include "nn/layers.h"
#include "nn/transformer.h"
#include "nn/world_model.h"

namespace wm::nn {

struct PolicyConfig {
  int64_t latent = 256;  // D: must equal the world model's latent
  int layers = 8;
  int heads = 8;
  int64_t ff = 512;
  int history = 10;  // h: the joint history holds h+1 states
  int64_t q_dim = 7;
  int64_t action_dim = 7;
  // q_hist enters and the action leaves in units of the training statistics (ProprioNorm buffers fitted by
  // train/proprio_stats.h): the head then predicts O(1) numbers instead of ≈ 0.05 rad/s. Off in the
  // paper's model and the reference.
  bool normalize_proprio = false;

  // Small sizes for gradient checks; the code path is the paper's.
  static PolicyConfig tiny();
  int64_t history_tokens() const { return history + 1; }
  int64_t tokens() const { return 3 + history_tokens(); }
};

// Children "p_z", "p_g", "p_e", "p_q", "pos", "layers", "norm", "head", initialized in that order.
class Policy : public Module {
 public:
  Policy(const PolicyConfig& cfg, Rng& rng);
  Policy(const PolicyConfig& cfg, uint64_t seed);
  // z (B,D), z_g (B,D), q_hist (B,h+1,q_dim) oldest first -> a (B,action_dim).
  Tensor forward(const Tensor& z, const Tensor& z_g, const Tensor& q_hist) const;
  PolicyConfig cfg;
  std::shared_ptr<Linear> p_z, p_g, p_e, p_q;
  std::shared_ptr<PositionalEmbedding> pos;  // (1, 3 + h+1, D)
  std::shared_ptr<TransformerEncoder> layers;
  std::shared_ptr<LayerNorm> norm;
  std::shared_ptr<Linear> head;          // D -> action_dim
  std::shared_ptr<ProprioNorm> proprio;  // q_hist in, the action out (identity unless fitted)
};

}  // namespace wm::nn
