// The baselines' eye-to-hand mapping against finite differences of the forward kinematics: the joint
// velocity it returns must move the tool with the asked twist, and move the target's points in the fixed
// camera's frame exactly as the asked eye-in-hand camera velocity would move a static scene.
#include <gtest/gtest.h>

#include <Eigen/Geometry>

#include "deploy/runtime/eye_to_hand.h"
#include "deploy/sim/sim_rig.h"

namespace {

using namespace wm::deploy;

const JointVector kNominal = {-0.0832, 0.564, 0.1587, 1.0457, 0.9372, -0.0634, 0.5498};

JointVector step(const JointVector& q, const JointVector& qd, double h) {
  JointVector out;
  for (int j = 0; j < kJoints; ++j) out[size_t(j)] = q[size_t(j)] + h * qd[size_t(j)];
  return out;
}

// Rotation vector of R (axis · angle).
Eigen::Vector3d log_so3(const Eigen::Matrix3d& R) {
  const Eigen::AngleAxisd aa(R);
  return aa.axis() * aa.angle();
}

struct Rig {
  SimRigConfig cfg;
  SimRig rig{cfg, kNominal};
  EyeToHandMapping map{rig.kinematics(), cfg.scene.camera_pose(), 1e-6};
};

TEST(EyeToHand, ToolTwistIsReproducedByTheJointVelocity) {
  Rig r;
  const RM75Kinematics& kin = r.rig.kinematics();
  const double h = 1e-6;
  for (int trial = 0; trial < 4; ++trial) {
    Twist tw;
    tw << 0.05 * (trial - 1.5), -0.03, 0.02 * trial, 0.1, -0.2 + 0.1 * trial, 0.05;
    const JointVector qd = r.map.from_tool_twist(tw, kNominal);
    const Pose a = kin.tool(step(kNominal, qd, -h)), b = kin.tool(step(kNominal, qd, h));
    const Eigen::Vector3d v = (b.translation() - a.translation()) / (2 * h);
    const Eigen::Vector3d w = log_so3(b.linear() * a.linear().transpose()) / (2 * h);
    EXPECT_LT((v - tw.head<3>()).norm(), 1e-6 + 1e-4 * tw.head<3>().norm()) << "trial " << trial;
    EXPECT_LT((w - tw.tail<3>()).norm(), 1e-6 + 1e-4 * tw.tail<3>().norm()) << "trial " << trial;
  }
}

TEST(EyeToHand, TargetPointsMoveAsTheEyeInHandCameraVelocityMovesAStaticScene) {
  Rig r;
  const RM75Kinematics& kin = r.rig.kinematics();
  const Pose cam_T_base = r.cfg.scene.camera_pose().inverse();
  // Points on the board (tool frame), like the tag's corners and a point off its plane.
  const std::vector<Eigen::Vector3d> points = {
      {0.033, 0.033, 0}, {-0.033, 0.033, 0}, {-0.033, -0.033, 0}, {0.1, -0.05, 0.02}};
  const double h = 1e-6;
  Twist v_c;
  v_c << 0.04, -0.02, 0.03, 0.15, -0.1, 0.25;
  const JointVector qd = r.map.from_camera_velocity(v_c, kNominal);
  const Pose a = cam_T_base * kin.tool(step(kNominal, qd, -h)),
             b = cam_T_base * kin.tool(step(kNominal, qd, h));
  const Pose now = cam_T_base * kin.tool(kNominal);
  for (const Eigen::Vector3d& p : points) {
    const Eigen::Vector3d X = now * p;
    const Eigen::Vector3d Xdot_fd = (b * p - a * p) / (2 * h);
    // A static point seen by a camera moving with (v, ω): Ẋ = −v − ω × X.
    const Eigen::Vector3d Xdot_law = -v_c.head<3>() - v_c.tail<3>().cross(X);
    EXPECT_LT((Xdot_fd - Xdot_law).norm(), 1e-5) << "point " << p.transpose();
  }
}

TEST(EyeToHand, DampingKeepsTheCommandFiniteAtASingularity) {
  SimRigConfig cfg;
  const JointVector q_zero{};  // stretched upright: joints 1, 3, 5 and 7 share an axis, rank-deficient J
  SimRig rig(cfg, q_zero);
  EyeToHandMapping map(rig.kinematics(), cfg.scene.camera_pose(), 0.05);
  Twist tw;
  tw << 0.1, 0.1, 0.1, 0.3, 0.3, 0.3;
  const JointVector qd = map.from_tool_twist(tw, q_zero);
  for (double v : qd) {
    EXPECT_TRUE(std::isfinite(v));
    EXPECT_LT(std::abs(v), 50.0);
  }
}

TEST(EyeToHand, RefusesBadArguments) {
  SimRigConfig cfg;
  SimRig rig(cfg, kNominal);
  EXPECT_THROW(EyeToHandMapping(rig.kinematics(), cfg.scene.camera_pose(), -1.0), std::invalid_argument);
  Pose bad = Pose::Identity();
  bad.translation().x() = std::numeric_limits<double>::quiet_NaN();
  EXPECT_THROW(EyeToHandMapping(rig.kinematics(), bad, 0.01), std::invalid_argument);
}

}  // namespace
