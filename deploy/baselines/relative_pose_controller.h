#pragma once
// A pose-regression baseline behind the controller interface (VSNet-E2H, SPEC §9): an estimator reads the
// frame and says where the goal TCP pose is relative to the current one; the controller takes a bounded
// SE(3) increment toward it (translation and rotation angle each clipped), commands a proportional tool
// twist, bounds it in Cartesian space and maps it to joints through the damped Jacobian pseudo-inverse. The
// estimator is an interface so the wiring can be tested apart from any network's accuracy.
#include <optional>
#include <string>

#include "deploy/baselines/image_law_controller.h"
#include "deploy/rm75_kinematics.h"
#include "deploy/runtime/eye_to_hand.h"
#include "deploy/runtime/visual_controller.h"

namespace wm::deploy {

class RelativePoseEstimator {
 public:
  virtual ~RelativePoseEstimator() = default;
  // The goal TCP pose in the current TCP frame (tool_current⁻¹ · tool_goal), from this frame; nullopt when
  // the estimator has nothing this frame.
  virtual std::optional<Pose> estimate(const Frame& frame) = 0;
};

struct RelativePoseControlConfig {
  double gain = 0.5;            // 1/s: twist = gain · bounded increment
  double max_step_m = 0.05;     // translation of one increment
  double max_step_rad = 0.175;  // rotation angle of one increment (10°)
  CartesianBounds bounds;       // on the commanded twist
};

class RelativePoseController final : public VisualController {
 public:
  RelativePoseController(std::string name, RelativePoseEstimator& estimator, const EyeToHandMapping& mapping,
                         const RelativePoseControlConfig& cfg);
  const char* name() const override { return name_.c_str(); }
  void start(double t) override;
  const ControlUpdate& update(const Frame& frame, const JointVector& q, double t) override;
  const Twist& last_tool_twist() const { return tool_twist_; }

 private:
  std::string name_;
  RelativePoseEstimator& estimator_;
  const EyeToHandMapping& mapping_;
  RelativePoseControlConfig cfg_;
  Twist tool_twist_ = Twist::Zero();
  ControlUpdate out_;
};

}  // namespace wm::deploy
