#pragma once
// The simulated eye-to-hand rig: the simulated RM75 and the fixed camera that renders it, on one
// simulated clock. The collector, the runtime and the closed-loop trials talk to it only through the
// Robot and Camera interfaces; the ground-truth accessors are for data logging and evaluation.
#include <memory>

#include "core/config.h"
#include "deploy/camera.h"
#include "deploy/clock.h"
#include "deploy/rm75_kinematics.h"
#include "deploy/sim/renderer.h"
#include "deploy/sim/sim_robot.h"

namespace wm::deploy {

struct SimRigConfig {
  SimRobotConfig robot;
  double mount_offset = 0.06;  // m from the flange to the board centre along the flange z axis
  SceneConfig scene;
};

// {"robot": {"tau", "latency", "speed_scale", "mount_offset"}, "scene": {…scene keys…}}, all optional.
SimRigConfig parse_sim_rig_config(ConfigReader& reader);

// The arm's link segments for configuration q, as capsules for the renderer (base frame).
std::vector<Capsule> arm_capsules(const RM75Kinematics& kin, const JointVector& q);

class SimRig {
 public:
  SimRig(const SimRigConfig& cfg, const JointVector& q0);

  Robot& robot() { return robot_; }
  SimRobot& sim_robot() { return robot_; }
  Camera& camera() { return camera_; }
  SimClock& clock() { return clock_; }
  const RM75Kinematics& kinematics() const { return kin_; }
  const Renderer& renderer() const { return renderer_; }

  // Renders what the camera sees now, with ground truth (evaluation and logging only).
  RenderOutput render_now(uint64_t frame_seed);
  SceneState scene_at(const JointVector& q, double t) const;
  // Seed for the next frame's sensor noise; the camera advances it on every grab.
  void set_noise_seed(uint64_t seed) { camera_.seed = seed; }
  // Makes the camera an RGB-D camera: each Frame also carries the rendered depth (the ViT-VS-E2H baseline's
  // sensor). Off by default, so no RGB-only method can see depth.
  void set_depth_sensor(bool on) { camera_.depth_sensor = on; }
  // Ground truth of the frame the camera delivered last (tag corners, mask, depth). Evaluation and
  // logging only: it never reaches a model input or the controller, which see Camera::grab's RGB.
  const RenderOutput& last_ground_truth() const { return camera_.last; }

 private:
  struct RigCamera : Camera {
    SimRig* rig = nullptr;
    uint64_t seed = 0;
    bool depth_sensor = false;
    RenderOutput last;
    bool grab(Frame& out) override;
    Intrinsics intrinsics() const override;
  };
  SimRigConfig cfg_;
  SimClock clock_;
  SimRobot robot_;
  RM75Kinematics kin_;
  Renderer renderer_;
  RigCamera camera_;
};

}  // namespace wm::deploy
