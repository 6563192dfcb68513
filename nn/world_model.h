#pragma once
// The WM-VS world model: a visual adapter on dense descriptor maps, a causal temporal encoder over the
// last h+1 steps, a latent dynamics model and a servo-error head. The layout mirrors the PyTorch
// reference (shared/anchors/torch_wmvs.py) module for module, so weights map one to one
// (tests/torch_reference/world_model_ref.py holds the name mapping).
#include <cstdint>
#include <memory>
#include <vector>

#include "core/rng.h"
#include "nn/layers.h"
#include "nn/transformer.h"

namespace wm::nn {

struct WorldModelConfig {
  int64_t latent = 256;  // D: adapter output, token width, z
  int layers = 8;
  int heads = 8;
  int64_t ff = 512;
  int history = 10;  // h: the encoder sees at most h+1 tokens
  // Residual branch channel widths, one depthwise+pointwise stage each; every stage after the first halves
  // the spatial size.
  std::vector<int64_t> adapter_widths = {64, 128, 128};
  int pool = 8;  // anchor branch: adaptive average pool to pool x pool
  // The anchor projection depends on this seed only, not on the model's init seed, so the fixed
  // projection is the same across runs that differ in initialization (as the reference's own generator).
  uint64_t anchor_seed = 1234;
  int groups = 8;  // GroupNorm groups in the adapter
  int64_t error_dim = 4;
  int64_t dynamics_hidden = 512;
  int64_t error_hidden = 256;
  int64_t q_dim = 7;
  int64_t action_dim = 7;
  int64_t in_channels = 33;  // 32 descriptor channels + 1 mask channel
  int64_t image_size = 32;   // square input maps
  // Fixed affine maps that bring the joint state, the actions and Δt to unit scale before they meet the
  // latent (ProprioNorm); their statistics come from the training split (train/proprio_stats.h). Off in
  // the paper's model and the reference: there a·Δt (≈ 0.01 rad) enters f next to a unit-scale z.
  bool normalize_proprio = false;
  // Adds a trainable projection of the mask channel's shape moments (MaskMoments) to the adapter output.
  // Off in the paper's model: there the target's position, scale and orientation must be read off the
  // maps by the convolutions, which do not resolve them finely (BENCHMARKS, Stage 1).
  bool mask_moments = false;

  // Small sizes for gradient checks; the code path is the paper's.
  static WorldModelConfig tiny();
  int64_t tokens() const { return history + 1; }
  int64_t token_in() const { return latent + q_dim + action_dim + 1; }  // [v, q, a_prev, dt]
};

// Buffers, identity by default: q ↦ (q − q_mean)·q_scale, action ↦ action·action_scale,
// Δt ↦ (Δt − dt_mean)·dt_scale. Saved with the weights, so the runtime applies the training statistics.
class ProprioNorm : public Module {
 public:
  ProprioNorm(int64_t q_dim, int64_t action_dim);
  Tensor q(const Tensor& q) const;                 // (…, q_dim)
  Tensor action(const Tensor& a) const;            // (…, action_dim)
  Tensor action_from_unit(const Tensor& u) const;  // the inverse of action()
  Tensor dt(const Tensor& dt) const;               // (…, 1)
  // Sets the statistics: scale = 1/std (1/RMS for actions); a constant input (std ≈ 0) is only centred.
  void set(const std::vector<double>& q_mean, const std::vector<double>& q_std,
           const std::vector<double>& action_rms, double dt_mean, double dt_std);
  Tensor q_mean, q_scale, action_scale, dt_mean, dt_scale;
};

// The target mask's shape summary, a fixed function of the last input channel (the tracked mask):
// (N,C,S,S) -> (N,7) = [4·c_u, 4·c_v, ½·log((area + ½)/S²), c₂, s₂, c₄, s₄], with c the mask's centroid in
// grid units centred on the map (u, v ∈ [−½, ½]) and (c_k, s_k) the k-th angular harmonic of the mass
// about it, E[r^k cos kψ], E[r^k sin kψ] over E[r^k]: the 2nd sees elongation, the 4th a square's
// corners, so their angles move with the target's in-plane rotation. An empty mask gives finite values.
class MaskMoments {
 public:
  static constexpr int64_t kFeatures = 7;
  MaskMoments(int64_t in_channels, int64_t image_size);
  Tensor forward(const Tensor& x) const;  // differentiable in x
 private:
  int64_t channels_, size_;
  Tensor u_, v_;  // (1,S²) cell centres
};

// (N,C,S,S) -> (N,D) = LayerNorm(anchor + residual) [+ moments(MaskMoments(x)) with mask_moments].
class VisualAdapter : public Module {
 public:
  VisualAdapter(const WorldModelConfig& cfg, Rng& rng);
  Tensor forward(const Tensor& x) const;
  WorldModelConfig cfg;
  Tensor anchor_proj;  // buffer (C·pool², D), never trained
  // dw[i]: depthwise 3x3 (stride 1 for i = 0, else 2), pw[i]: pointwise, gn[i]: GroupNorm.
  std::vector<std::shared_ptr<Conv2d>> dw, pw;
  std::vector<std::shared_ptr<GroupNorm>> gn;
  std::shared_ptr<Linear> proj;  // flattened last stage -> D
  std::shared_ptr<LayerNorm> norm;
  std::shared_ptr<Linear> moments;  // (7 -> D), only with cfg.mask_moments
  std::unique_ptr<MaskMoments> mask_moments;
};

class TemporalEncoder : public Module {
 public:
  TemporalEncoder(const WorldModelConfig& cfg, Rng& rng);
  // v (B,L,D), q (B,L,q_dim), a_prev (B,L,action_dim), dt (B,L,1), 1 <= L <= h+1 -> z (B,D): the
  // normalized output at the last token, under a causal mask.
  Tensor forward(const Tensor& v, const Tensor& q, const Tensor& a_prev, const Tensor& dt) const;
  // v_g (B,D) -> z_g (B,D): one token at position 0 whose proprio fields are zeros, so the goal latent
  // never depends on the goal joint state.
  Tensor encode_goal(const Tensor& v_g) const;
  WorldModelConfig cfg;
  std::shared_ptr<ProprioNorm> proprio;  // q, a_prev (rad/s), Δt of the tokens
  std::shared_ptr<Linear> tok;
  std::shared_ptr<PositionalEmbedding> pos;
  std::shared_ptr<TransformerEncoder> layers;
  std::shared_ptr<LayerNorm> norm;

 private:
  Tensor encode_tokens(const Tensor& tokens) const;  // (B,L,token_in) -> (B,D)
};

class Dynamics : public Module {
 public:
  Dynamics(const WorldModelConfig& cfg, Rng& rng);
  // z (B,D), q (B,q_dim), dq_dt (B,action_dim) = joint velocity command · dt, dt (B,1) -> z_next (B,D)
  // = z + MLP([z, q, dq_dt, dt]).
  Tensor forward(const Tensor& z, const Tensor& q, const Tensor& dq_dt, const Tensor& dt) const;
  WorldModelConfig cfg;
  std::shared_ptr<ProprioNorm> proprio;  // q, q̇·Δt (rad), Δt
  std::shared_ptr<MLP> mlp;
};

class ErrorHead : public Module {
 public:
  ErrorHead(const WorldModelConfig& cfg, Rng& rng);
  // z, z_g (B,D) -> e (B,error_dim) = MLP([z, z_g, z - z_g]).
  Tensor forward(const Tensor& z, const Tensor& z_g) const;
  WorldModelConfig cfg;
  std::shared_ptr<MLP> mlp;
};

// Children "adapter", "encoder", "dyn", "err", initialized in that order from one generator.
class WorldModel : public Module {
 public:
  WorldModel(const WorldModelConfig& cfg, Rng& rng);
  WorldModel(const WorldModelConfig& cfg, uint64_t seed);
  WorldModelConfig cfg;
  std::shared_ptr<VisualAdapter> adapter;
  std::shared_ptr<TemporalEncoder> encoder;
  std::shared_ptr<Dynamics> dyn;
  std::shared_ptr<ErrorHead> err;
};

}  // namespace wm::nn
