#include "deploy/baselines/image_law_controller.h"

#include <algorithm>
#include <chrono>
#include <stdexcept>

namespace wm::deploy {

Twist bound_tool_twist(const Twist& tw, const CartesianBounds& b) {
  const double lin = tw.head<3>().norm(), ang = tw.tail<3>().norm();
  double scale = 1;
  if (lin > b.max_linear_m_s) scale = std::min(scale, b.max_linear_m_s / lin);
  if (ang > b.max_angular_rad_s) scale = std::min(scale, b.max_angular_rad_s / ang);
  return tw * scale;
}

ImageLawController::ImageLawController(std::string name, Law law, const EyeToHandMapping& mapping,
                                       const CartesianBounds& bounds, bool needs_depth)
    : name_(std::move(name)),
      law_(std::move(law)),
      mapping_(mapping),
      bounds_(bounds),
      needs_depth_(needs_depth) {
  if (!law_) throw std::invalid_argument(name_ + ": no control law");
  if (!(bounds.max_linear_m_s > 0) || !(bounds.max_angular_rad_s > 0))
    throw std::invalid_argument(name_ + ": Cartesian speed bounds must be positive");
}

void ImageLawController::start(double /*t*/) {
  step_ = CameraVelocityStep{};
  tool_twist_.setZero();
}

const ControlUpdate& ImageLawController::update(const Frame& frame, const JointVector& q, double /*t*/) {
  const auto t0 = std::chrono::steady_clock::now();
  step_ = law_(frame);
  out_.perception_ms =
      std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  out_.reliable = step_.ok && step_.camera_velocity.allFinite();
  out_.progress = out_.reliable ? step_.feature_error : std::numeric_limits<double>::quiet_NaN();
  if (out_.reliable) {
    tool_twist_ =
        bound_tool_twist(mapping_.tool_twist_from_camera_velocity(step_.camera_velocity, q), bounds_);
    out_.velocity = mapping_.from_tool_twist(tool_twist_, q);
  } else {
    tool_twist_.setZero();
    out_.velocity.fill(0);
  }
  return out_;
}

}  // namespace wm::deploy
