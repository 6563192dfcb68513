#pragma once
// The statistics of the proprioceptive inputs on the training split, for the world model's ProprioNorm
// buffers (WorldModelConfig::normalize_proprio).
#include "nn/policy.h"
#include "nn/world_model.h"
#include "train/windows.h"

namespace wm::train {

// Per joint over every training frame: q mean and standard deviation; the RMS of the previous action
// a_prev (rad/s, the encoder's token) and of a·Δt (rad, the dynamics' input) over the frames an action led
// into; Δt mean and standard deviation. Writes them into model.encoder->proprio and model.dyn->proprio.
void fit_proprio_norm(nn::WorldModel& model, const TrajectorySet& train);
// The policy's: q as above, the action (rad/s) by its RMS; Δt is not a policy input.
void fit_policy_norm(nn::Policy& policy, const TrajectorySet& train);

}  // namespace wm::train
