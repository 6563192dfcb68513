#pragma once
// Start/goal pairs of the closed-loop trials (SPEC §8, paper §IV-A): seeded and reproducible, a pure
// function of (sampler config, rig config, trial index), never of the model, so every method and every
// study faces the same pairs. A pair is accepted when both endpoints lie in the safe region with the tag
// detected at both, the detected corner RMSE between the two endpoint images lies in corner_rmse_px, and
// the TCP translation and rotation between them (forward kinematics of the board centre) lie in
// translation_mm and rotation_deg.
//
// The TCP poses, the projected corners of the cheap pre-screen and the endpoint tags are the evaluation
// protocol's ground truth: they choose where a trial starts and ends, and never reach the controller, which
// only ever sees the goal image, its target region and the live frames.
#include <cstdint>
#include <string>
#include <vector>

#include "core/config.h"
#include "deploy/sim/sim_rig.h"
#include "train/endpoint_sampling.h"

namespace wm::train {

struct Range {
  double lo = 0, hi = 0;
  bool contains(double v) const { return v >= lo && v <= hi; }
  // How far v lies outside, in units of the range's width (0 inside).
  double violation(double v) const;
};

struct TrialSamplerConfig {
  uint64_t seed = 11;
  Workspace workspace;             // the safe region (configs/collect/default.json's by default)
  Range corner_rmse_px{400, 500};  // the paper's ranges by default
  Range translation_mm{300, 400};
  Range rotation_deg{19, 61};
  int64_t max_attempts = 200000;    // joint-space draws per pair; each costs two FK evaluations
  double prescreen_margin_px = 25;  // projected RMSE this far outside the range is not rendered
};

// {"seed", "workspace": {"nominal_q", "half_range", "limit_margin"}, "corner_rmse_px": [lo, hi],
//  "translation_mm": [lo, hi], "rotation_deg": [lo, hi], "max_attempts", "prescreen_margin_px"}, all
//  optional. Calls finish() on what it opens (not on `reader`).
TrialSamplerConfig parse_trial_sampler_config(ConfigReader& reader);

struct TrialPair {
  int64_t index = 0;
  deploy::JointVector start{}, goal{};
  uint64_t start_seed = 0, goal_seed = 0;       // sensor-noise seeds of the screened endpoint renders
  double corner_rmse_px = 0;                    // detected, between the screened endpoint images
  double translation_mm = 0, rotation_deg = 0;  // TCP (board centre), forward kinematics
  int64_t attempts = 0;                         // draws it took
};

// The rig the pairs are screened on: the trial rig with the nominal scene (board target, textured
// background, no distractor), so a study's scene overrides do not change the pairs.
deploy::SimRigConfig sampling_rig_config(const deploy::SimRigConfig& trial_rig);

// Pair `index`. Throws std::runtime_error naming the ranges, the closest pair found and the largest corner
// RMSE reached when max_attempts draws find none.
TrialPair sample_trial_pair(const TrialSamplerConfig& cfg, const deploy::SimRig& sampling_rig, int64_t index);

// Pairs 0..count-1 on a rig built from sampling_rig_config(trial_rig).
std::vector<TrialPair> sample_trial_pairs(const TrialSamplerConfig& cfg,
                                          const deploy::SimRigConfig& trial_rig, int64_t count);

// What the workspace can reach: `draws` joint-space draws (the sampler's stream for trial 0), the projected
// corner RMSE, TCP translation and rotation of every pair with both tags in view, as a Markdown report
// (quantiles, the share inside each configured range and inside all three, the largest corner RMSE with
// the TCP ranges met). Renders nothing: the detected RMSE of accepted pairs stays within
// prescreen_margin_px of the projected one.
std::string survey_workspace(const TrialSamplerConfig& cfg, const deploy::SimRigConfig& trial_rig,
                             int64_t draws);

// TCP (tool-frame) pose error between two joint configurations: evaluation ground truth.
struct TcpError {
  double translation_mm = 0, rotation_deg = 0;
};
TcpError tcp_error(const deploy::RM75Kinematics& kin, const deploy::JointVector& q,
                   const deploy::JointVector& q_goal);

}  // namespace wm::train
