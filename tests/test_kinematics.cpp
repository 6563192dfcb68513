#include <gtest/gtest.h>

#include "deploy/rm75_kinematics.h"
#include "deploy/sim/sim_robot.h"

using namespace wm::deploy;

namespace {
JointVector sample_q(uint64_t seed) {
  // Deterministic configurations well inside the limits.
  JointVector q;
  uint64_t x = seed * 6364136223846793005ULL + 1442695040888963407ULL;
  for (int i = 0; i < kJoints; ++i) {
    x = x * 6364136223846793005ULL + 1442695040888963407ULL;
    q[i] = (double((x >> 11) % 10000) / 10000.0 - 0.5) * 2.0;  // [-1, 1) rad
  }
  return q;
}
}  // namespace

TEST(RM75, FlangeHeightAtZero) {
  RM75Kinematics k;
  JointVector q{};
  Pose f = k.flange(q);
  EXPECT_NEAR(f.translation().z(), 0.8505, 1e-9);
  EXPECT_NEAR(f.translation().x(), 0.0, 1e-9);
  EXPECT_NEAR(f.translation().y(), 0.0, 1e-9);
  // Every frame origin is on the base z axis when the arm is straight up.
  for (const Pose& p : k.link_frames(q)) EXPECT_NEAR(p.translation().head<2>().norm(), 0.0, 1e-9);
}

TEST(RM75, ToolOffsetIsApplied) {
  Pose mount = Pose::Identity();
  mount.translate(Eigen::Vector3d(0, 0, 0.05));
  RM75Kinematics k(mount);
  EXPECT_NEAR(k.tool(JointVector{}).translation().z(), 0.9005, 1e-9);
}

TEST(RM75, JacobianMatchesFiniteDifferences) {
  Pose mount = Pose::Identity();
  mount.translate(Eigen::Vector3d(0.02, -0.01, 0.06));
  RM75Kinematics k(mount);
  for (uint64_t s = 0; s < 5; ++s) {
    JointVector q = sample_q(s);
    auto J = k.jacobian(q);
    const double h = 1e-6;
    for (int i = 0; i < kJoints; ++i) {
      JointVector qp = q, qm = q;
      qp[i] += h, qm[i] -= h;
      Pose tp = k.tool(qp), tm = k.tool(qm);
      Eigen::Vector3d v = (tp.translation() - tm.translation()) / (2 * h);
      // Angular velocity from the rotation change: R(q+h) R(q-h)ᵀ ≈ exp([ω]× 2h).
      Eigen::AngleAxisd d(tp.linear() * tm.linear().transpose());
      Eigen::Vector3d w = d.axis() * d.angle() / (2 * h);
      for (int r = 0; r < 3; ++r) {
        EXPECT_NEAR(J(r, i), v[r], 1e-6) << "linear row " << r << " joint " << i;
        EXPECT_NEAR(J(3 + r, i), w[r], 1e-6) << "angular row " << r << " joint " << i;
      }
    }
  }
}

TEST(RM75, Limits) {
  JointLimits l = rm75_limits();
  EXPECT_NEAR(l.upper[1], 130 * M_PI / 180, 1e-12);
  EXPECT_NEAR(l.max_speed[2], 225 * M_PI / 180, 1e-12);
  EXPECT_TRUE(within_limits(JointVector{}, l, 0.1));
  JointVector q{};
  q[3] = 2.4;  // 137.5° > 135°
  EXPECT_FALSE(within_limits(q, l));
}

TEST(SimRobot, FollowsTargetsWithLagLatencyAndSpeedLimits) {
  SimClock clock;
  SimRobotConfig cfg;
  SimRobot robot(cfg, clock, JointVector{});
  JointVector target{};
  target[0] = 0.5;  // small step: lag-limited
  target[1] = 3.0;  // beyond the limit: clamped at 130°
  robot.send_joint_targets(target);
  clock.sleep_until(cfg.latency * 0.5);
  EXPECT_EQ(robot.read_state().q[0], 0.0) << "nothing moves before the latency has passed";
  clock.sleep_until(cfg.latency + 0.1);
  RobotState s = robot.read_state();
  EXPECT_GT(s.q[0], 0.0);
  EXPECT_LT(s.q[0], 0.5);
  JointLimits l = rm75_limits();
  for (int i = 0; i < kJoints; ++i) EXPECT_LE(std::abs(s.dq[i]), l.max_speed[i] + 1e-9);
  // Joint 2's distance would need 37 rad/s with tau alone: it moves at its speed limit instead.
  EXPECT_NEAR(s.dq[1], l.max_speed[1], 1e-6);
  clock.sleep_until(5.0);
  s = robot.read_state();
  EXPECT_NEAR(s.q[0], 0.5, 1e-6);
  EXPECT_NEAR(s.q[1], l.upper[1], 1e-9);
  robot.stop();
  double q_at_stop = robot.read_state().q[0];
  robot.send_joint_targets(JointVector{});
  robot.stop();  // clears the pending target too
  clock.sleep_until(6.0);
  EXPECT_NEAR(robot.read_state().q[0], q_at_stop, 1e-12);
}

TEST(SimRobot, RejectsBadInput) {
  SimClock clock;
  JointVector bad{};
  bad[0] = 10;
  EXPECT_THROW(SimRobot(SimRobotConfig{}, clock, bad), std::invalid_argument);
  SimRobot r(SimRobotConfig{}, clock, JointVector{});
  JointVector nan{};
  nan[2] = std::nan("");
  EXPECT_THROW(r.send_joint_targets(nan), std::invalid_argument);
  SimRobotConfig c;
  c.tau = 0;
  EXPECT_THROW(SimRobot(c, clock, JointVector{}), std::invalid_argument);
}

TEST(RM75, InverseKinematicsRoundTrip) {
  Pose mount = Pose::Identity();
  mount.translate(Eigen::Vector3d(0, 0, 0.06));
  RM75Kinematics k(mount);
  JointLimits l = rm75_limits();
  for (uint64_t s = 10; s < 15; ++s) {
    JointVector q = sample_q(s);
    Pose target = k.tool(q);
    JointVector seed = q;
    for (double& v : seed) v += 0.2;
    auto sol = k.inverse(target, seed, l);
    ASSERT_TRUE(sol.has_value()) << "seed " << s;
    Pose got = k.tool(*sol);
    EXPECT_LT((got.translation() - target.translation()).norm(), 1e-4);
    EXPECT_LT(Eigen::AngleAxisd(got.linear() * target.linear().transpose()).angle(), 1e-3);
  }
}
