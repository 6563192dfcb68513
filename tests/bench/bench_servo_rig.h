#pragma once
// What the runtime benchmarks share: a model file with random weights and an oriented-gradient channel
// map (the backbone of configs/label/default.json), and simulated frames of the default rig's arm moving
// in a straight joint-space line toward its goal.
#include <algorithm>
#include <string>
#include <vector>

#include <opencv2/core.hpp>

#include "../runtime_fixture.h"
#include "deploy/sim/sim_rig.h"

namespace wm::bench {

// layers = 0 keeps the configs' (paper) depth; the perception needs only the backbone, tracker settings
// and channel map, so a perception benchmark can use one layer.
inline void write_random_model_file(const std::string& path, int layers = 0) {
  nn::WorldModelConfig wm_cfg;
  nn::PolicyConfig pol_cfg;
  if (layers > 0) wm_cfg.layers = pol_cfg.layers = layers;
  nn::WorldModel wm(wm_cfg, uint64_t(1));
  nn::Policy policy(pol_cfg, uint64_t(2));
  Rng rng(3);
  testing::write_random_perception_model(path, wm, policy, 0.3, rng);  // 0.3 as configs/label/default.json
}

inline const deploy::JointVector kBenchGoalQ{-0.0832, 0.564, 0.1587, 1.0457, 0.9372, -0.0634, 0.5498};
inline const deploy::JointVector kBenchStartQ{0.12, 0.66, 0.0, 0.9, 1.1, 0.1, 0.8};

inline deploy::SimRigConfig bench_rig_config() {
  deploy::SimRigConfig cfg;
  cfg.scene.cam_position = {1.0, 0.0, 0.5};  // configs/collect/default.json and configs/deploy/sim.json
  return cfg;
}

// `frames` frames from kBenchStartQ to kBenchGoalQ, rendered with seeds 100, 101, …
inline std::vector<cv::Mat> render_approach(deploy::SimRig& rig, int frames) {
  std::vector<cv::Mat> rendered;
  for (int k = 0; k < frames; ++k) {
    deploy::JointVector qk;
    const double s = double(k) / std::max(1, frames - 1);
    for (int j = 0; j < deploy::kJoints; ++j)
      qk[size_t(j)] = kBenchStartQ[size_t(j)] + s * (kBenchGoalQ[size_t(j)] - kBenchStartQ[size_t(j)]);
    rig.sim_robot().reset(qk);
    rendered.push_back(rig.render_now(uint64_t(100 + k)).rgb.clone());
  }
  return rendered;
}

}  // namespace wm::bench
