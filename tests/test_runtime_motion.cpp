// Joint command limiting (motion_limits.h) and velocity-to-position interpolation (joint_interpolator.h).
#include <gtest/gtest.h>

#include <atomic>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <thread>

#include "deploy/runtime/joint_interpolator.h"
#include "deploy/runtime/motion_limits.h"

using namespace wm;
using namespace wm::deploy;

namespace {

constexpr double kDeg = M_PI / 180.0;
constexpr double kTick = 1.0 / 30;  // s

JointVector zeros() { return JointVector{}; }

// Largest |a_i - b_i|.
double max_abs_diff(const JointVector& a, const JointVector& b) {
  double m = 0;
  for (int i = 0; i < kJoints; ++i) m = std::max(m, std::abs(a[i] - b[i]));
  return m;
}

// Whether v = s · w for one s >= 0.
void expect_parallel(const JointVector& v, const JointVector& w) {
  int ref = 0;
  for (int i = 0; i < kJoints; ++i)
    if (std::abs(w[i]) > std::abs(w[ref])) ref = i;
  const double s = v[ref] / w[ref];
  EXPECT_GE(s, 0);
  for (int i = 0; i < kJoints; ++i) EXPECT_NEAR(v[i], s * w[i], 1e-12) << "joint " << i;
}

}  // namespace

TEST(MotionLimits, DefaultsAreTheHardwareLimitsWithMargins) {
  const JointLimits hw = rm75_limits();
  const MotionLimits m;
  for (int i = 0; i < kJoints; ++i) {
    EXPECT_NEAR(m.lower[i], hw.lower[i] + 5 * kDeg, 1e-12);
    EXPECT_NEAR(m.upper[i], hw.upper[i] - 5 * kDeg, 1e-12);
    EXPECT_NEAR(m.max_speed[i], 0.5 * hw.max_speed[i], 1e-12);
    EXPECT_EQ(m.max_accel[i], 2.0);
  }
  EXPECT_EQ(m.max_step_deg, 10);
  EXPECT_THROW(MotionLimits(hw, 200), std::invalid_argument);  // no range left
  EXPECT_THROW(MotionLimits(hw, 5, 0), std::invalid_argument);
}

TEST(MotionLimits, ParseReadsKeysAndRejectsUnknownOnes) {
  auto r = ConfigReader::from_string(
      R"({"position_margin_deg": 10, "speed_fraction": 0.25, "max_accel": 3, "max_step_deg": 5})", "m.json");
  const MotionLimits m = parse_motion_limits(r);
  const JointLimits hw = rm75_limits();
  EXPECT_NEAR(m.lower[2], hw.lower[2] + 10 * kDeg, 1e-12);
  EXPECT_NEAR(m.upper[6], hw.upper[6] - 10 * kDeg, 1e-12);
  EXPECT_NEAR(m.max_speed[3], 0.25 * hw.max_speed[3], 1e-12);
  EXPECT_EQ(m.max_accel[0], 3);
  EXPECT_EQ(m.max_step_deg, 5);

  auto empty = ConfigReader::from_string("{}", "e.json");
  const MotionLimits d = parse_motion_limits(empty);
  EXPECT_EQ(d.lower, MotionLimits().lower);
  EXPECT_EQ(d.max_speed, MotionLimits().max_speed);

  auto typo = ConfigReader::from_string(R"({"speed_fraktion": 0.3})", "t.json");
  try {
    parse_motion_limits(typo);
    FAIL() << "unknown key accepted";
  } catch (const ConfigError& e) {
    EXPECT_NE(std::string(e.what()).find("speed_fraktion"), std::string::npos) << e.what();
  }
  auto range = ConfigReader::from_string(R"({"speed_fraction": 1.5})", "r.json");
  EXPECT_THROW(parse_motion_limits(range), ConfigError);
}

TEST(LimitVelocity, SpeedClampScalesTheWholeVectorAndKeepsDirection) {
  // A high acceleration limit isolates the speed rule.
  const MotionLimits m(rm75_limits(), 5, 0.5, 50.0);
  const JointVector requested = {4.0, 2.0, 0.0, -1.0, 0.5, 0.0, -3.0};
  const JointVector v = limit_velocity(requested, zeros(), zeros(), 0.2, m);
  expect_parallel(v, requested);
  double worst = 0;
  for (int i = 0; i < kJoints; ++i) {
    EXPECT_LE(std::abs(v[i]), m.max_speed[i] + 1e-12) << "joint " << i;
    worst = std::max(worst, std::abs(v[i]) / m.max_speed[i]);
  }
  EXPECT_NEAR(worst, 1.0, 1e-12);  // the most limited joint runs exactly at its limit

  // A command inside every limit passes unchanged.
  const JointVector slow = {0.1, -0.2, 0.05, 0.0, 0.3, -0.1, 0.2};
  EXPECT_EQ(limit_velocity(slow, slow, zeros(), 0.2, MotionLimits()), slow);
}

TEST(LimitVelocity, AccelerationLimitScalesTheChange) {
  const MotionLimits m;  // 2 rad/s²: 0.4 rad/s per 0.2 s command
  const JointVector requested = {0.3, -0.6, 0.1, 0.0, 0.0, 0.2, 0.0};
  JointVector previous = zeros();
  const JointVector v = limit_velocity(requested, previous, zeros(), 0.2, m);
  EXPECT_NEAR(max_abs_diff(v, previous), 0.4, 1e-12);
  expect_parallel(v, requested);  // from rest the change is the velocity itself
  // It reaches the request after ceil(0.6 / 0.4) = 2 commands and then stays.
  previous = v;
  previous = limit_velocity(requested, previous, zeros(), 0.2, m);
  EXPECT_LT(max_abs_diff(previous, requested), 1e-12);
  // Braking is limited as much as speeding up.
  const JointVector stopped = limit_velocity(zeros(), requested, zeros(), 0.1, m);
  EXPECT_NEAR(max_abs_diff(stopped, requested), 0.2, 1e-12);
}

TEST(LimitVelocity, JointNearItsLimitBrakesToZeroAtTheLimit) {
  const MotionLimits m;
  const double dt = 0.2, a = m.max_accel[1];
  JointVector q = zeros();
  for (double p : {1.0, 0.0}) {  // previous command toward the limit: cruising, or from rest
    JointVector requested = zeros();
    requested[1] = 1.0;   // toward upper
    requested[2] = -1.0;  // toward lower, far away
    JointVector previous = requested;
    previous[1] = p;
    for (double d : {0.5, 0.3, 0.1, 0.05, 0.0, -0.01}) {
      q[1] = m.upper[1] - d;
      const JointVector v = limit_velocity(requested, previous, q, dt, m);
      // What it covers while blending from p to v over the period, then braking at max_accel.
      const double travel = v[1] < p ? (p + v[1]) / 2 * dt : v[1] * dt;
      const double stop_at = travel + v[1] * v[1] / (2 * a);
      SCOPED_TRACE("previous " + std::to_string(p) + ", distance " + std::to_string(d));
      EXPECT_GE(v[1], 0);
      if (v[1] > 0) {
        EXPECT_LE(stop_at, d + 1e-12);
      }
      if (v[1] > 0 && v[1] < 1.0 && v[1] < p + a * dt - 1e-12) {
        EXPECT_NEAR(stop_at, d, 1e-12) << "the largest such v";
      }
      EXPECT_LE(q[1] + v[1] * dt, std::max(q[1], m.upper[1]) + 1e-12);
      EXPECT_EQ(v[2], -1.0) << "a joint far from its limit is not slowed by another joint's limit";
    }
  }
  q[1] = m.upper[1] - 0.3;
  JointVector cruising = zeros();
  cruising[1] = 1.0;
  EXPECT_NEAR(limit_velocity(cruising, cruising, q, dt, m)[1], 2 * (-0.1 + std::sqrt(0.01 + 0.2)), 1e-12);
  // At (or beyond) the limit, motion back inside is free.
  q[1] = m.upper[1] + 0.01;
  JointVector back = zeros();
  back[1] = -0.5;
  EXPECT_EQ(limit_velocity(back, back, q, dt, m)[1], -0.5);
}

TEST(LimitVelocity, NonFiniteInputIsRefused) {
  const MotionLimits m;
  JointVector bad = zeros();
  bad[3] = std::numeric_limits<double>::quiet_NaN();
  EXPECT_FALSE(all_finite(bad));
  EXPECT_TRUE(all_finite(zeros()));
  JointVector inf = zeros();
  inf[6] = std::numeric_limits<double>::infinity();
  EXPECT_FALSE(all_finite(inf));
  try {
    limit_velocity(bad, zeros(), zeros(), 0.2, m);
    FAIL() << "NaN accepted";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("joint 4"), std::string::npos) << e.what();
  }
  EXPECT_THROW(limit_velocity(zeros(), zeros(), inf, 0.2, m), std::invalid_argument);
  EXPECT_THROW(limit_velocity(zeros(), inf, zeros(), 0.2, m), std::invalid_argument);
  EXPECT_THROW(limit_velocity(zeros(), zeros(), zeros(), 0.0, m), std::invalid_argument);
}

TEST(JointInterpolator, ConstantCommandGivesTheRampedDisplacement) {
  const MotionLimits m;
  JointInterpolator interp(m);  // blend 0.2 s
  const JointVector q0 = {0.1, -0.2, 0.3, 0.4, -0.5, 0.6, 0.0};
  const JointVector v = {0.2, -0.1, 0.05, 0.3, 0.0, -0.25, 0.1};
  interp.reset(q0, 0.0);
  interp.set_command(v, 0.0);
  JointVector target{};
  for (int k = 1; k <= 30; ++k) {
    if (k % 6 == 0) interp.set_command(v, k * kTick);  // the policy repeats itself at 5 Hz
    ASSERT_TRUE(interp.tick(k * kTick, target)) << "tick " << k;
  }
  // From rest the first 0.2 s ramp linearly to v (covering v·0.1 s), then 0.8 s at v: v·0.9 s in all.
  for (int i = 0; i < kJoints; ++i) EXPECT_NEAR(target[i] - q0[i], 0.9 * v[i], 1e-9) << "joint " << i;
  EXPECT_EQ(interp.step_clamp_count(), 0);
}

TEST(JointInterpolator, RampBoundsTheVelocityChangeBetweenTicks) {
  JointInterpolator interp(MotionLimits{});
  interp.reset(zeros(), 0.0);
  JointVector up = zeros(), down = zeros();
  up[0] = 0.6;
  down[0] = -0.6;
  interp.set_command(up, 0.0);
  JointVector previous = zeros(), target{};
  double previous_speed = 0, worst_change = 0, reached = 0;
  for (int k = 1; k <= 60; ++k) {
    if (k == 13) interp.set_command(down, 12.5 * kTick);  // between ticks, mid-way through the motion
    ASSERT_TRUE(interp.tick(k * kTick, target));
    const double speed = (target[0] - previous[0]) / kTick;
    worst_change = std::max(worst_change, std::abs(speed - previous_speed));
    reached = std::min(reached, speed);
    previous_speed = speed;
    previous = target;
  }
  // A linear blend over 0.2 s changes the tick-averaged velocity by at most Δv · tick / blend.
  EXPECT_LE(worst_change, 1.2 * kTick / 0.2 + 1e-9);
  EXPECT_NEAR(reached, -0.6, 1e-9);  // and it does get to the new command
  // The velocity is continuous across a command.
  JointInterpolator probe(MotionLimits{});
  probe.reset(zeros(), 0.0);
  probe.set_command(up, 0.0);
  const double before = probe.velocity_at(0.1)[0];
  probe.set_command(down, 0.1);
  EXPECT_NEAR(probe.velocity_at(0.1)[0], before, 1e-12);
  EXPECT_NEAR(before, 0.3, 1e-12);
}

TEST(JointInterpolator, TargetNeverCrossesTheLimitOver1000Ticks) {
  const MotionLimits m;
  // Through the whole pipeline: limit_velocity brakes, the interpolator integrates.
  JointInterpolator interp(m);
  JointVector q0 = zeros();
  q0[1] = m.upper[1] - 0.5;
  interp.reset(q0, 0.0);
  JointVector requested = zeros(), command = zeros(), target{};
  requested[1] = 1.0;  // rad/s toward the upper limit, forever
  double speed = 0, previous = q0[1], worst_speed_change = 0;
  for (int k = 1; k <= 1000; ++k) {
    const double now = k * kTick;
    if (k % 6 == 1) {
      command = limit_velocity(requested, command, interp.position_at(now), 0.2, m);
      interp.set_command(command, now);
    }
    ASSERT_TRUE(interp.tick(now, target));
    ASSERT_LE(target[1], m.upper[1]) << "tick " << k;
    const double next_speed = (target[1] - previous) / kTick;
    worst_speed_change = std::max(worst_speed_change, std::abs(next_speed - speed));
    speed = next_speed;
    previous = target[1];
  }
  EXPECT_NEAR(target[1], m.upper[1], 1e-6);
  EXPECT_LT(std::abs(speed), 1e-9);
  // It brakes at max_accel instead of being stopped by the range clamp (which would be a ~1 rad/s step).
  EXPECT_LE(worst_speed_change, m.max_accel[1] * kTick + 1e-6);

  // The interpolator's own clamp holds even for a command that bypasses limit_velocity.
  JointInterpolator raw(m);
  raw.reset(q0, 0.0);
  JointVector fast = zeros();
  fast[1] = 50.0;
  fast[5] = -50.0;
  raw.set_command(fast, 0.0);
  for (int k = 1; k <= 1000; ++k) {
    ASSERT_TRUE(raw.tick(k * kTick, target));
    ASSERT_LE(target[1], m.upper[1]);
    ASSERT_GE(target[5], m.lower[5]);
  }
  EXPECT_EQ(target[1], m.upper[1]);
  EXPECT_EQ(target[5], m.lower[5]);
}

TEST(JointInterpolator, StartOutsideTheRangeIsNotPulledIn) {
  const MotionLimits m;
  JointVector q0 = zeros();
  q0[0] = m.upper[0] + 0.02;  // inside the hardware range, outside the safe sub-range
  JointInterpolator interp(m);
  interp.reset(q0, 0.0);
  JointVector target{};
  ASSERT_TRUE(interp.tick(kTick, target));
  EXPECT_EQ(target[0], q0[0]);  // no jump to the limit
  JointVector out = zeros(), in = zeros();
  out[0] = 0.5;
  interp.set_command(out, kTick);
  ASSERT_TRUE(interp.tick(0.5, target));
  EXPECT_EQ(target[0], q0[0]);  // no further out either
  in[0] = -0.5;
  interp.set_command(in, 0.5);
  ASSERT_TRUE(interp.tick(1.0, target));
  EXPECT_LT(target[0], q0[0]);  // but free to come back
}

TEST(JointInterpolator, StepBoundHoldsAcrossAHugeGap) {
  const MotionLimits m;
  JointInterpolator interp(m, {.blend_s = 0.0});
  interp.reset(zeros(), 0.0);
  JointVector v = zeros();
  v[0] = 1.5;
  v[3] = -0.75;
  interp.set_command(v, 0.0);
  JointVector previous{}, target{};
  ASSERT_TRUE(interp.tick(kTick, previous));
  ASSERT_TRUE(interp.tick(1.0, target));  // the tick thread stalled for ~1 s: 1.45 rad of motion
  const double step = max_abs_diff(target, previous);
  EXPECT_LE(step, 10 * kDeg + 1e-12);
  EXPECT_NEAR(step, 10 * kDeg, 1e-12);
  EXPECT_NEAR(target[3] - previous[3], -0.5 * (target[0] - previous[0]), 1e-12) << "direction kept";
  EXPECT_EQ(interp.step_clamp_count(), 1);
  // What did not fit is dropped: the next target moves on at the commanded speed, no catching up.
  previous = target;
  ASSERT_TRUE(interp.tick(1.0 + kTick, target));
  EXPECT_NEAR(target[0] - previous[0], 1.5 * kTick, 1e-12);
  EXPECT_EQ(interp.step_clamp_count(), 1);
  // A far longer gap, where the range clamp also engages, still moves no joint more than 10°.
  previous = target;
  ASSERT_TRUE(interp.tick(100.0, target));
  EXPECT_LE(max_abs_diff(target, previous), 10 * kDeg + 1e-12);
  EXPECT_EQ(interp.step_clamp_count(), 2);
}

TEST(JointInterpolator, MinPeriodRefusesEarlyTicks) {
  JointInterpolator interp(MotionLimits{});
  interp.reset(zeros(), 0.0);
  JointVector target{};
  EXPECT_FALSE(interp.tick(0.010, target));  // the reset position counts as sent
  EXPECT_TRUE(interp.tick(kTick, target));
  EXPECT_FALSE(interp.tick(kTick + 0.010, target));
  EXPECT_FALSE(interp.tick(kTick - 0.010, target));  // time going backwards
  EXPECT_TRUE(interp.tick(2 * kTick, target));
  EXPECT_TRUE(interp.tick(3 * kTick, target));
}

TEST(JointInterpolator, StopHoldsTheLastTarget) {
  JointInterpolator interp(MotionLimits{});
  interp.reset(zeros(), 0.0);
  JointVector v = zeros();
  v[4] = 0.4;
  interp.set_command(v, 0.0);
  JointVector held{}, target{};
  for (int k = 1; k <= 10; ++k) ASSERT_TRUE(interp.tick(k * kTick, held));
  // A command between the last tick and stop() integrates motion that was never sent; stop drops it.
  interp.set_command(v, 10.5 * kTick);
  interp.stop();
  EXPECT_EQ(interp.velocity_at(11 * kTick), zeros());
  for (int k = 11; k <= 40; ++k) {
    ASSERT_TRUE(interp.tick(k * kTick, target));
    ASSERT_EQ(target, held) << "tick " << k;
  }
  // A new command ramps up from zero again.
  interp.set_command(v, 40 * kTick);
  ASSERT_TRUE(interp.tick(41 * kTick, target));
  EXPECT_GT(target[4], held[4]);
  EXPECT_LT(target[4] - held[4], v[4] * kTick);
}

TEST(JointInterpolator, NonFiniteCommandIsRefusedAndStops) {
  JointInterpolator interp(MotionLimits{});
  JointVector target{};
  EXPECT_THROW(interp.tick(0.0, target), std::logic_error);  // before reset
  interp.reset(zeros(), 0.0);
  JointVector v = zeros();
  v[0] = 0.3;
  interp.set_command(v, 0.0);
  ASSERT_TRUE(interp.tick(kTick, target));
  JointVector bad = v;
  bad[2] = std::numeric_limits<double>::quiet_NaN();
  try {
    interp.set_command(bad, kTick);
    FAIL() << "NaN accepted";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("joint 3"), std::string::npos) << e.what();
  }
  EXPECT_EQ(interp.velocity_at(kTick), zeros());
  JointVector after{};
  ASSERT_TRUE(interp.tick(2 * kTick, after));
  EXPECT_EQ(after, target);
  JointVector bad_q = zeros();
  bad_q[6] = std::numeric_limits<double>::infinity();
  EXPECT_THROW(interp.reset(bad_q, 0.0), std::invalid_argument);
}

TEST(JointInterpolator, CommandsAndTicksFromTwoThreads) {
  const MotionLimits m;
  JointInterpolator interp(m, {.blend_s = 0.2, .min_period_s = 0.0});
  interp.reset(zeros(), 0.0);
  std::atomic<bool> done = false;
  std::atomic<int> violations = 0;
  std::thread ticker([&] {
    JointVector previous = zeros(), target{};
    for (int k = 1; !done; ++k)
      if (interp.tick(k * 1e-4, target)) {
        for (int i = 0; i < kJoints; ++i)
          if (target[i] > m.upper[i] || target[i] < m.lower[i] ||
              std::abs(target[i] - previous[i]) > 10 * kDeg)
            ++violations;
        previous = target;
      }
  });
  JointVector v = zeros();
  for (int c = 0; c < 2000; ++c) {
    for (int i = 0; i < kJoints; ++i) v[i] = (c % 2 ? 1.0 : -1.0) * (i + 1) * 0.1;
    interp.set_command(v, c * 1e-3);
  }
  done = true;
  ticker.join();
  EXPECT_EQ(violations, 0);
}
