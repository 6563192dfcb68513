#pragma once
// The Stage 1 objective (paper eq. 4, SPEC §6):
//   L = L_z + λe·L_e(ê_t, e_t) + λf·L_e(ê_{t+1}, e_{t+1}) [+ λΔ·L_e(ê_{t+1} − ê_t, e_{t+1} − e_t)]
//   L_z = SmoothL1(ẑ_{t+1}, sg[z_{t+1}]) + mean(1 − cos(ẑ_{t+1}, sg[z_{t+1}]))
//   ẑ_{t+1} = f(z_t, q_t, a_t·Δt_t, Δt_t),  ê = g(z, z_g)
// with z_{t+1} the encoder on frames t−h+1 … t+1, computed without gradients (the target does not move
// to meet the prediction), L_e the smooth-L1 in σ units averaged over the valid samples (m_t for the
// current term, m_{t+1} for the next one). The error head predicts in σ units: ê/σ.
// The bracketed term is not in the paper (λΔ = 0 there): it supervises the change the action causes
// directly (masked by m_t·m_{t+1}), where the paper's terms only reach it as a difference of two estimates
// each much less precise than the one-step change.
#include <string>
#include <vector>

#include "core/config.h"
#include "nn/world_model.h"
#include "train/windows.h"

namespace wm::train {

struct Stage1LossConfig {
  double lambda_e = 1.0, lambda_f = 0.5;
  double lambda_delta = 0;  // the predicted-change term (0 = the paper's loss)
  double beta = 1.0;        // smooth-L1 transition point, for both L_z and L_e
  bool latent = true;       // L_z on (false: only error terms, a diagnostic variant)
};
Stage1LossConfig read_stage1_loss_config(ConfigReader& r);

struct Stage1Outputs {
  Tensor loss;                        // 0-d, the objective (graph attached when grad is on)
  Tensor l_z_smooth_l1, l_z_cosine;   // 0-d: SmoothL1 term and mean(1 − cos)
  Tensor l_e_current, l_e_next;       // 0-d masked means (zero when no sample of the batch is valid)
  Tensor l_e_delta;                   // 0-d, defined when lambda_delta > 0
  Tensor e_hat_t, e_hat_tp1;          // (B, 4) σ units
  Tensor z_t, z_pred, z_target, z_g;  // (B, D)
};

// Elementwise smooth-L1 (PyTorch's formula, no reduction), built from differentiable ops.
Tensor smooth_l1_elementwise(const Tensor& pred, const Tensor& target, double beta);

// Per sample, the sample of the batch whose window is its successor (same trajectory and shift, t + 1), or
// −1. Its z_t is the sample's next-latent target (stage1_forward reuses it instead of encoding again).
std::vector<int64_t> successor_windows(const WindowBatch& batch);

// `fixed_target`, when defined, replaces the computed next-latent target. The target is a stop-gradient,
// so finite differences, which move it along with the weights, only agree with the analytic gradient
// when it is held fixed: the gradient check uses this.
Stage1Outputs stage1_forward(const nn::WorldModel& model, const WindowBatch& batch,
                             const Stage1LossConfig& cfg, const Tensor& fixed_target = Tensor());

}  // namespace wm::train
