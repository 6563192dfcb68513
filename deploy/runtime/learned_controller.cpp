#include "deploy/runtime/learned_controller.h"

#include <chrono>

namespace wm::deploy {

LearnedController::LearnedController(const FrozenModel& model, ServoPerception& perception,
                                     const GainConfig& gain, double nominal_period)
    : perception_(perception),
      controller_(model, gain, nominal_period),
      input_(size_t(model.input_floats()), 0.0f) {}

void LearnedController::start(double /*t*/) { controller_.start(perception_.goal_input()); }

const ControlUpdate& LearnedController::update(const Frame& frame, const JointVector& q, double t) {
  const auto t0 = std::chrono::steady_clock::now();
  out_.reliable = perception_.process(frame.rgb, input_.data());
  out_.perception_ms =
      std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  const PolicyUpdate& u = controller_.update(input_.data(), q, t);
  out_.velocity = u.scaled;
  out_.progress = u.d_hat;
  out_.policy = &u;
  return out_;
}

}  // namespace wm::deploy
