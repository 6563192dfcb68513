#include "deploy/rm75_kinematics.h"

#include <algorithm>
#include <cmath>

namespace wm::deploy {

namespace {

constexpr double kDeg = M_PI / 180.0;
constexpr double kAlphaDeg[kJoints] = {0, -90, 90, -90, 90, -90, 90};
constexpr double kDmm[kJoints] = {240.5, 0, 256, 0, 210, 0, 144};

Pose mdh_step(double alpha, double theta, double d) {
  Pose t = Pose::Identity();
  t.rotate(Eigen::AngleAxisd(alpha, Eigen::Vector3d::UnitX()));
  t.rotate(Eigen::AngleAxisd(theta, Eigen::Vector3d::UnitZ()));
  t.translate(Eigen::Vector3d(0, 0, d));
  return t;
}

}  // namespace

JointLimits rm75_limits() {
  const double pos_deg[kJoints] = {178, 130, 178, 135, 178, 128, 360};
  const double speed_deg[kJoints] = {180, 180, 225, 225, 225, 225, 225};
  JointLimits l;
  for (int i = 0; i < kJoints; ++i) {
    l.lower[i] = -pos_deg[i] * kDeg;
    l.upper[i] = pos_deg[i] * kDeg;
    l.max_speed[i] = speed_deg[i] * kDeg;
  }
  return l;
}

RM75Kinematics::RM75Kinematics(const Pose& flange_T_tool) : flange_T_tool_(flange_T_tool) {}

std::array<Pose, 8> RM75Kinematics::link_frames(const JointVector& q) const {
  std::array<Pose, 8> f;
  f[0] = Pose::Identity();
  for (int i = 0; i < kJoints; ++i) f[i + 1] = f[i] * mdh_step(kAlphaDeg[i] * kDeg, q[i], kDmm[i] * 1e-3);
  return f;
}

Pose RM75Kinematics::flange(const JointVector& q) const { return link_frames(q)[7]; }
Pose RM75Kinematics::tool(const JointVector& q) const { return flange(q) * flange_T_tool_; }

Eigen::Matrix<double, 6, kJoints> RM75Kinematics::jacobian(const JointVector& q) const {
  std::array<Pose, 8> f = link_frames(q);
  Eigen::Vector3d p = (f[7] * flange_T_tool_).translation();
  Eigen::Matrix<double, 6, kJoints> J;
  for (int i = 0; i < kJoints; ++i) {
    // Joint i+1 turns about the z axis of frame i+1 (modified DH puts the joint axis on its own frame).
    Eigen::Vector3d z = f[i + 1].linear().col(2), o = f[i + 1].translation();
    J.block<3, 1>(0, i) = z.cross(p - o);
    J.block<3, 1>(3, i) = z;
  }
  return J;
}

std::optional<JointVector> RM75Kinematics::inverse(const Pose& target, const JointVector& seed,
                                                   const JointLimits& limits, int iterations) const {
  JointVector q = seed;
  for (int it = 0; it < iterations; ++it) {
    Pose cur = tool(q);
    Eigen::Matrix<double, 6, 1> err;
    err.head<3>() = target.translation() - cur.translation();
    Eigen::AngleAxisd rot(target.linear() * cur.linear().transpose());
    err.tail<3>() = rot.axis() * rot.angle();
    if (err.head<3>().norm() < 1e-4 && rot.angle() < 1e-2 * kDeg) return q;
    auto J = jacobian(q);
    // dq = Jᵀ (J Jᵀ + λ² I)⁻¹ e, with the step capped so the linearization stays valid.
    // Damping fades with the error: robust far from the target, Gauss-Newton fast near it.
    const double lambda = 0.05 * std::min(1.0, err.norm() / 0.05) + 1e-6;
    Eigen::Matrix<double, 6, 6> A =
        J * J.transpose() + lambda * lambda * Eigen::Matrix<double, 6, 6>::Identity();
    Eigen::Matrix<double, kJoints, 1> dq = J.transpose() * A.ldlt().solve(err);
    double n = dq.norm();
    if (n > 0.2) dq *= 0.2 / n;
    for (int i = 0; i < kJoints; ++i) q[i] = std::clamp(q[i] + dq[i], limits.lower[i], limits.upper[i]);
  }
  return std::nullopt;
}

bool within_limits(const JointVector& q, const JointLimits& limits, double margin) {
  for (int i = 0; i < kJoints; ++i)
    if (!(q[i] >= limits.lower[i] + margin && q[i] <= limits.upper[i] - margin)) return false;
  return true;
}

}  // namespace wm::deploy
