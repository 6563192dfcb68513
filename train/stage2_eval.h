#pragma once
// Stage 2 evaluation on one split (issue 6), every window of the split with the recorded goal image:
//  - action error of the policy's a_t against the logged action a_t^D (rad/s), per joint and mean, as MAE and
//    smooth-L1, next to a "zero action" and a "training-mean action" predictor;
//  - L_next: the frozen world model's ê_{t+1} under the policy's action against the observed e_{t+1}
//    (σ units, steps with m_t·m_{t+1} = 1), next to the same under the logged and under a zero action;
//  - contraction of the imagined K-step rollouts (samples with m_t = 1; ê_0 = g(z_t, z_g)):
//      "contracting"  d(ê_K) < d(ê_0): the rollout ends closer to the goal than the model thinks it starts;
//      "hinge at every k"  d(ê_k) ≤ ρ^k·d(e_t) + ε for k = 1 … K: no term of L_contract is active;
//    for the policy, the logged action held for K steps and a zero action.
#include <array>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "data/feature_dataset.h"
#include "nn/policy.h"
#include "nn/world_model.h"
#include "train/stage2_loss.h"
#include "train/windows.h"

namespace wm::train {

// The mean logged action a_t (t = 0 … T−2) of the listed trajectories, read without their adapter inputs:
// the "predict the mean action" baseline.
std::array<float, 7> mean_action(const data::FeatureDatasetReader& reader,
                                 const std::vector<int64_t>& indices, ActionSource action);

nlohmann::json evaluate_stage2(const nn::WorldModel& wm, const nn::Policy& policy, const TrajectorySet& split,
                               const std::array<float, 7>& mean_action, const Stage2LossConfig& loss,
                               int64_t batch);
std::string stage2_report_markdown(const nlohmann::json& report);

// One row per report (full model and ablations): the columns that compare them.
std::string stage2_comparison_markdown(const std::vector<std::pair<std::string, nlohmann::json>>& reports);

}  // namespace wm::train
