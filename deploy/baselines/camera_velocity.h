#pragma once
// What an image-based law hands the eye-to-hand mapping (deploy/runtime/eye_to_hand.h).
#include <cmath>
#include <limits>
#include <string>

#include <Eigen/Core>

namespace wm::deploy {

using Twist = Eigen::Matrix<double, 6, 1>;  // (vx, vy, vz, wx, wy, wz)

// The CAMERA velocity, in the camera frame (OpenCV axes: x right, y down, z forward), that the classic
// eye-in-hand law v_c = −λ L⁺ (s − s*) asks for: how the camera would have to move relative to a static
// scene. The eye-to-hand caller turns it into the target's motion and into joint velocities.
struct CameraVelocityStep {
  Twist camera_velocity = Twist::Zero();
  double feature_error = std::numeric_limits<double>::quiet_NaN();  // ‖s − s*‖ of the law's features
  bool ok = false;
  std::string why;  // when !ok: one sentence
};

}  // namespace wm::deploy
