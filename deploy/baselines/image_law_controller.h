#pragma once
// An image-based baseline behind the controller interface (SPEC §9): its law turns each frame into an
// eye-in-hand camera velocity (deploy/baselines/camera_velocity.h), the tool twist it implies is bounded in
// Cartesian space (one factor for the whole twist, so its direction is kept), and the eye-to-hand mapping
// turns it into q̇. When the law has no estimate this cycle (no tag, too few correspondences) the command is
// zero and the cycle is marked unreliable; the servo loop's lost-target watchdog and the trial's supervisor
// decide when that ends the run.
#include <functional>
#include <string>

#include "deploy/baselines/camera_velocity.h"
#include "deploy/runtime/eye_to_hand.h"
#include "deploy/runtime/visual_controller.h"

namespace wm::deploy {

struct CartesianBounds {
  double max_linear_m_s = 0.10;    // tool-origin speed
  double max_angular_rad_s = 0.5;  // tool angular speed
};

class ImageLawController final : public VisualController {
 public:
  // The law sees the whole frame; what it reads of it is the law's contract (stated at each law).
  using Law = std::function<CameraVelocityStep(const Frame& frame)>;
  ImageLawController(std::string name, Law law, const EyeToHandMapping& mapping,
                     const CartesianBounds& bounds, bool needs_depth = false);
  const char* name() const override { return name_.c_str(); }
  bool needs_depth() const override { return needs_depth_; }
  void start(double t) override;
  const ControlUpdate& update(const Frame& frame, const JointVector& q, double t) override;
  // The law's last output (tests, logs).
  const CameraVelocityStep& last_step() const { return step_; }
  // The tool twist (base frame) commanded last, after the bounds.
  const Twist& last_tool_twist() const { return tool_twist_; }

 private:
  std::string name_;
  Law law_;
  const EyeToHandMapping& mapping_;
  CartesianBounds bounds_;
  bool needs_depth_;
  CameraVelocityStep step_;
  Twist tool_twist_ = Twist::Zero();
  ControlUpdate out_;
};

// Scales `tool_twist` (linear first, base frame) down by one factor so both parts respect `bounds`.
Twist bound_tool_twist(const Twist& tool_twist, const CartesianBounds& bounds);

}  // namespace wm::deploy
