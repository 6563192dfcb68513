#pragma once
// The common output of the image-based geometric baselines (Moment-VS, 4-point IBVS): a camera velocity.
#include <limits>
#include <string>

#include <Eigen/Core>

namespace wm::deploy {

using Twist = Eigen::Matrix<double, 6, 1>;  // (vx, vy, vz) in m/s, then (wx, wy, wz) in rad/s

// An image-based law's output: the CAMERA velocity, in the camera frame (OpenCV axes: x right, y down,
// z forward), that the classic eye-in-hand law v_c = −λ L⁺ (s − s*) asks for, i.e. how the camera would
// have to move relative to a static scene. (The eye-to-hand mapping to the moving target and to joints is
// done by the caller.)
struct CameraVelocityStep {
  Twist camera_velocity = Twist::Zero();
  double feature_error = std::numeric_limits<double>::quiet_NaN();  // ‖s − s*‖ (units of the features)
  bool ok = false;
  std::string why;  // when !ok: what was wrong with the input; camera_velocity is then zero
};

}  // namespace wm::deploy
