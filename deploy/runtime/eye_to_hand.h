#pragma once
// Eye-to-hand velocity mapping for the baselines (SPEC §9): the camera is fixed and the target rides on the
// tool, so the motion an eye-in-hand law asks of the camera is produced by moving the target the opposite
// way. A camera twist (v, ω) relative to a static scene moves scene points by Ẋ = −v − ω × X (camera frame);
// the target moving rigidly does the same when its points move by Ẋ = v_o + ω_o × X with v_o = −v, ω_o = −ω.
// That target twist, expressed at the tool origin and rotated into the base frame through the eye-to-hand
// extrinsics, is turned into q̇ by the damped pseudo-inverse of the tool Jacobian. Uses the measured joints,
// the arm model and the camera calibration only.
#include "deploy/baselines/camera_velocity.h"
#include "deploy/rm75_kinematics.h"
#include "deploy/types.h"

namespace wm::deploy {

class EyeToHandMapping {
 public:
  // base_T_camera: the calibrated extrinsics (camera axes as OpenCV's). damping: λ of the damped least
  // squares J⁺ = Jᵀ (J Jᵀ + λ² I)⁻¹, in the Jacobian's units (m, rad); it keeps q̇ finite near singularities.
  EyeToHandMapping(const RM75Kinematics& kinematics, const Pose& base_T_camera, double damping = 0.01);

  // q̇ (rad/s) that moves the target as an eye-in-hand camera velocity `camera_velocity` would move the scene.
  JointVector from_camera_velocity(const Twist& camera_velocity, const JointVector& q) const;
  // The tool's twist in the base frame: linear velocity of the tool origin and angular velocity (m/s, rad/s).
  Twist tool_twist_from_camera_velocity(const Twist& camera_velocity, const JointVector& q) const;
  // q̇ (rad/s) for a tool twist in the base frame (linear velocity of the tool origin first).
  JointVector from_tool_twist(const Twist& tool_twist_base, const JointVector& q) const;

  const RM75Kinematics& kinematics() const { return kin_; }
  const Pose& base_T_camera() const { return base_T_camera_; }

 private:
  const RM75Kinematics& kin_;
  Pose base_T_camera_;
  double damping_;
};

}  // namespace wm::deploy
