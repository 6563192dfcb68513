#pragma once
// The learned controller's policy update (SPEC §7, paper §III-E): the new frame's adapter input joins a ring
// buffer of the last h+1 keyframes, the temporal encoder turns it into z_t, the error head predicts ê_t
// against the goal latent, the policy returns q̇, and a bounded gain from d(ê) attenuates it near the goal.
// Reads only the adapter input and the measured joint state: no depth, tag or ground truth. Allocates
// nothing after construction.
#include <array>
#include <vector>

#include "core/config.h"
#include "deploy/runtime/frozen_model.h"
#include "deploy/types.h"

namespace wm::deploy {

// gain = clamp(d(ê) / saturation, minimum, 1): full speed away from the goal, attenuated inside the
// neighbourhood where the predicted error falls below `saturation` (σ units, d = RMS over components).
struct GainConfig {
  bool enabled = true;  // and the model's own runtime.predicted_error_gain (off for the no-guidance ablation)
  double saturation = 0.5;
  double minimum = 0.1;
};
// {"enabled": true, "saturation": 0.5, "minimum": 0.1}, all optional.
GainConfig parse_gain_config(ConfigReader& reader);

struct PolicyUpdate {
  JointVector action{};          // rad/s, the policy's raw output
  JointVector scaled{};          // rad/s, after the gain (before the motion limits)
  std::array<float, 4> e_hat{};  // predicted servo error, σ units
  double d_hat = 0;              // d(ê) = RMS of ê
  double gain = 1;
  double adapter_ms = 0, encoder_ms = 0, policy_ms = 0;  // model time split
};

class ServoController {
 public:
  // `nominal_period` (s) is Δt of the repeated first keyframe, as the training windows fill their history.
  ServoController(const FrozenModel& model, const GainConfig& gain, double nominal_period);
  // Encodes the goal latent and empties the history. goal_input: model.input_floats() values.
  void start(const float* goal_input);
  // One update from the frame's adapter input and the measured joints (rad) at time t (s).
  const PolicyUpdate& update(const float* input, const JointVector& q, double t);
  const std::vector<float>& goal_latent() const { return z_g_; }
  const std::vector<float>& latent() const { return z_; }
  bool gain_enabled() const { return gain_enabled_; }

 private:
  const FrozenModel& model_;
  GainConfig gain_;
  bool gain_enabled_;
  double nominal_period_;
  InferenceWorkspace ws_;
  int64_t L_, D_, Q_, A_;
  // Oldest first, (L,D), (L,Q), (L,A), (L): what the encoder and the policy read.
  std::vector<float> v_, q_, a_prev_, dt_;
  std::vector<float> v_new_, z_, z_g_, e_, act_;
  JointVector q_last_{};
  double t_last_ = 0;
  bool started_ = false, has_frame_ = false;
  PolicyUpdate out_;
};

}  // namespace wm::deploy
