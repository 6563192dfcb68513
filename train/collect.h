#pragma once
// Data collection on the simulated rig, following SPEC §4 / the paper's §IV-A: endpoint pairs screened
// by AprilTag detection on rendered frames, 3 s settling, goal and initial images, then a goal-directed
// demonstrator (varied speed profiles, detours, pauses, overshoot and noise) logged at 5 Hz.
// Every trajectory is a pure function of (config, seed, index), so an interrupted collection resumed
// later produces the same file as a straight run.
#include <atomic>
#include <functional>
#include <string>

#include "data/raw_dataset.h"
#include "deploy/sim/sim_rig.h"

namespace wm::train {

struct DemonstratorConfig {
  double min_duration = 6.0, max_duration = 14.0;  // s for the nominal motion
  double detour = 0.25;                            // max amplitude (rad) of the mid-course joint-space detour
  double noise = 0.03;                             // rad, amplitude of the smooth tracking noise
  double pause_probability = 0.3;
  double overshoot_probability = 0.25, overshoot = 0.06;  // rad past the goal before correcting
  double hold = 2.0;                                      // s logged at the goal after the motion
};

struct CollectConfig {
  uint64_t seed = 1;
  int64_t trajectories = 1000;
  uint64_t split_seed = 7;
  double frame_rate = 5.0, command_rate = 30.0, settle = 3.0;
  int jpeg_quality = 90;
  deploy::JointVector nominal_q{};   // centre of the safe sampling region
  deploy::JointVector half_range{};  // half-widths of the region (rad)
  double limit_margin = 0.1;         // rad kept clear of every joint limit
  double min_corner_rmse = 60.0;     // px between the endpoints' detected tag corners
  int max_attempts = 200;            // endpoint pairs tried per trajectory
  DemonstratorConfig demo;
  deploy::SimRigConfig rig;
  std::string json;  // the config file's text, stored in the dataset
};

// Reads configs/collect/<name>.json strictly (unknown keys and impossible values are refused by name).
CollectConfig load_collect_config(const std::string& path);

// Trajectory `index` of the collection: deterministic given the config.
data::TrajectoryRecord collect_trajectory(const CollectConfig& cfg, deploy::SimRig& rig, int64_t index);

// Appends trajectories completed()..planned-1 to `out`; stops early (after finishing the current
// trajectory) when `stop` becomes true. `progress(done, total)` is called after each trajectory.
void collect(const CollectConfig& cfg, data::RawDatasetWriter& out, const std::atomic<bool>& stop,
             const std::function<void(int64_t, int64_t)>& progress);

}  // namespace wm::train
