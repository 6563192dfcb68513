#include "deploy/baselines/relative_pose_controller.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <stdexcept>

#include <Eigen/Geometry>

namespace wm::deploy {

RelativePoseController::RelativePoseController(std::string name, RelativePoseEstimator& estimator,
                                               const EyeToHandMapping& mapping,
                                               const RelativePoseControlConfig& cfg)
    : name_(std::move(name)), estimator_(estimator), mapping_(mapping), cfg_(cfg) {
  if (!(cfg.gain > 0) || !(cfg.max_step_m > 0) || !(cfg.max_step_rad > 0))
    throw std::invalid_argument(name_ + ": gain and step bounds must be positive");
}

void RelativePoseController::start(double /*t*/) { tool_twist_.setZero(); }

const ControlUpdate& RelativePoseController::update(const Frame& frame, const JointVector& q, double /*t*/) {
  const auto t0 = std::chrono::steady_clock::now();
  const std::optional<Pose> rel = estimator_.estimate(frame);
  out_.perception_ms =
      std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  out_.reliable = rel && rel->matrix().allFinite();
  if (!out_.reliable) {
    tool_twist_.setZero();
    out_.velocity.fill(0);
    out_.progress = std::numeric_limits<double>::quiet_NaN();
    return out_;
  }
  // The increment in the current tool frame, then in the base frame: translation R_bt·t, rotation
  // R_bt·log(R).
  Eigen::Vector3d t = rel->translation();
  const Eigen::AngleAxisd aa(rel->linear());
  Eigen::Vector3d r = aa.axis() * aa.angle();
  out_.progress = t.norm();  // the estimated remaining translation (m)
  if (t.norm() > cfg_.max_step_m) t *= cfg_.max_step_m / t.norm();
  if (r.norm() > cfg_.max_step_rad) r *= cfg_.max_step_rad / r.norm();
  const Eigen::Matrix3d R_bt = mapping_.kinematics().tool(q).linear();
  Twist tw;
  tw.head<3>() = cfg_.gain * (R_bt * t);
  tw.tail<3>() = cfg_.gain * (R_bt * r);
  tool_twist_ = bound_tool_twist(tw, cfg_.bounds);
  out_.velocity = mapping_.from_tool_twist(tool_twist_, q);
  return out_;
}

}  // namespace wm::deploy
