#pragma once
// The Stage 2 objective (paper §III-D, L_contract is its eq. 9; SPEC §6), the world model frozen:
//   L = L_BC + λn·L_next + λc·L_contract + λ0·L_near
//   z_t, z_g     the frozen adapter + encoder on frames t−h … t and on the goal image, without gradients
//   imagined     a_{k−1} = π(z_{k−1}, z_g, q_hist),  z_k = f(z_{k−1}, q_{k−1}, a_{k−1}·Δt_t, Δt_t),
//   rollout      q_k = q_{k−1} + a_{k−1}·Δt_t (the history shifts by one), ê_k = g(z_k, z_g),  k = 1 … K,
//                from z_0 = z_t, q_0 = q_t, the history q_{t−h..t}; gradients flow through f and g into π
//   L_BC         SmoothL1(a_0, a_t^D) over every sample and joint
//   L_next       SmoothL1(ê_1, e_{t+1}) in σ units, masked mean over m_t·m_{t+1}
//   L_contract   (1/K) Σ_k [d(ê_k) − (ρ^k d(e_t) + ε)]_+, mean over the samples with m_t = 1
//   L_near       (1/K) Σ_k mean_j(a_{k−1,j}²) · exp(−d(e_t)/near_scale), mean over the samples with m_t = 1
// with d(e) = sqrt(mean(e²)) of a σ-unit error (the batch labels are σ units already). The two servo terms
// need the observed d(e_t), so a sample whose current label is invalid (m_t = 0) does not enter them
// (the PyTorch reference has no masks: with every m = 1 the objectives agree). The world model's
// parameters must be frozen (nn::Module::freeze) so that no gradient is accumulated into them.
#include <string>

#include "core/config.h"
#include "nn/policy.h"
#include "nn/world_model.h"
#include "train/windows.h"

namespace wm::train {

struct Stage2LossConfig {
  double lambda_n = 1.0, lambda_c = 1.0, lambda_0 = 0.05;
  int K = 3;                // imagined steps
  double rho = 0.9;         // contraction rate per step
  double epsilon = 0.02;    // slack of the hinge (σ units)
  double near_scale = 0.1;  // the near-goal weight exp(−d(e_t)/near_scale)
  double beta = 1.0;        // smooth-L1 transition point, for L_BC and L_next
};
Stage2LossConfig read_stage2_loss_config(ConfigReader& r);

// The frozen world model's latents of a batch (no graph).
struct Stage2Latents {
  Tensor z_t, z_g;  // (B, D)
};
Stage2Latents stage2_latents(const nn::WorldModel& wm, const WindowBatch& batch);

struct Stage2Outputs {
  Tensor loss;                              // 0-d objective (graph attached when grad is on)
  Tensor l_bc, l_next, l_contract, l_near;  // 0-d terms (masked means are 0 when nothing is valid)
  Tensor a0;                                // (B, action_dim) the policy's action at t
  Tensor e_hat_next;                        // (B, 4) ê_1 = g(f(z_t, q_t, a_0·Δt, Δt), z_g), σ units
  Tensor d_hat;                             // (B, K+1) d(ê_k), k = 0 … K, ê_0 = g(z_t, z_g); no graph
  Tensor d_t;                               // (B, 1) d(e_t) of the label
  Stage2Latents latents;
};

// `latents`, when given, replace the frozen encoder's (the gradient check and the evaluation reuse them).
Stage2Outputs stage2_forward(const nn::WorldModel& wm, const nn::Policy& policy, const WindowBatch& batch,
                             const Stage2LossConfig& cfg, const Stage2Latents* latents = nullptr);

// d(e) = sqrt(mean(e², last dim) + 1e-12) per row: (B, E) -> (B, 1). The tiny floor keeps the gradient
// finite at e = 0 and changes nothing measurable elsewhere.
Tensor servo_distance(const Tensor& e);

// The imagined K-step rollout under one fixed action (B, action_dim) at every step: the logged action held,
// or zero (the "no motion" baseline). No graph.
struct FixedActionRollout {
  Tensor e_hat_next;  // (B, 4) ê_1
  Tensor d_hat;       // (B, K+1) d(ê_k), k = 0 … K
};
FixedActionRollout rollout_fixed_action(const nn::WorldModel& wm, const WindowBatch& batch,
                                        const Stage2Latents& latents, const Tensor& action, int K);

}  // namespace wm::train
