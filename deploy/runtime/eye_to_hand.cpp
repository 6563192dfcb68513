#include "deploy/runtime/eye_to_hand.h"

#include <stdexcept>
#include <string>

#include <Eigen/Dense>

namespace wm::deploy {

EyeToHandMapping::EyeToHandMapping(const RM75Kinematics& kinematics, const Pose& base_T_camera,
                                   double damping)
    : kin_(kinematics), base_T_camera_(base_T_camera), damping_(damping) {
  if (!(damping >= 0) || !std::isfinite(damping))
    throw std::invalid_argument("EyeToHandMapping: damping must be finite and >= 0, got " +
                                std::to_string(damping));
  if (!base_T_camera.matrix().allFinite())
    throw std::invalid_argument("EyeToHandMapping: the camera extrinsics are not finite");
}

Twist EyeToHandMapping::tool_twist_from_camera_velocity(const Twist& v_c, const JointVector& q) const {
  // The target's twist in the camera frame, referred to the camera origin: (v_o, ω_o) = −(v, ω).
  const Eigen::Vector3d v_o = -v_c.head<3>(), w_o = -v_c.tail<3>();
  // Velocity of the tool origin p (camera frame): v_o + ω_o × p.
  const Eigen::Vector3d p_c = base_T_camera_.inverse() * kin_.tool(q).translation();
  const Eigen::Matrix3d R_bc = base_T_camera_.linear();
  Twist out;
  out.head<3>() = R_bc * (v_o + w_o.cross(p_c));
  out.tail<3>() = R_bc * w_o;
  return out;
}

JointVector EyeToHandMapping::from_tool_twist(const Twist& tool_twist_base, const JointVector& q) const {
  const Eigen::Matrix<double, 6, kJoints> J = kin_.jacobian(q);
  // J⁺ x = Jᵀ (J Jᵀ + λ² I)⁻¹ x: a 6×6 solve, well posed for any λ > 0 and at full rank for λ = 0.
  const Eigen::Matrix<double, 6, 6> JJt =
      J * J.transpose() + damping_ * damping_ * Eigen::Matrix<double, 6, 6>::Identity();
  const Eigen::Matrix<double, 6, 1> y = JJt.ldlt().solve(tool_twist_base);
  const Eigen::Matrix<double, kJoints, 1> qd = J.transpose() * y;
  JointVector out;
  for (int j = 0; j < kJoints; ++j) out[size_t(j)] = qd(j);
  return out;
}

JointVector EyeToHandMapping::from_camera_velocity(const Twist& camera_velocity, const JointVector& q) const {
  return from_tool_twist(tool_twist_from_camera_velocity(camera_velocity, q), q);
}

}  // namespace wm::deploy
