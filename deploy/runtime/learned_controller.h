#pragma once
// WM-VS behind the controller interface: the runtime perception (the model's backbone, the causal target
// tracker, the channel map) turns the frame's RGB into the adapter input, and the ServoController's policy
// update returns the gain-attenuated q̇. Reads Frame::rgb and the measured joints only: no depth, tag or
// ground truth.
#include <vector>

#include "deploy/runtime/servo_controller.h"
#include "deploy/runtime/servo_perception.h"
#include "deploy/runtime/visual_controller.h"

namespace wm::deploy {

class LearnedController final : public VisualController {
 public:
  // `nominal_period` (s): the control period, as ServoController takes it.
  LearnedController(const FrozenModel& model, ServoPerception& perception, const GainConfig& gain,
                    double nominal_period);
  const char* name() const override { return "WM-VS"; }
  void start(double t) override;
  const ControlUpdate& update(const Frame& frame, const JointVector& q, double t) override;
  const ServoController& servo_controller() const { return controller_; }

 private:
  ServoPerception& perception_;
  ServoController controller_;
  std::vector<float> input_;
  ControlUpdate out_;
};

}  // namespace wm::deploy
