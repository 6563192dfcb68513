#pragma once
// Software motion limits of the runtime: the learned policy's joint-velocity command is clamped here before
// the JointInterpolator turns it into streamed position targets. They are tighter than the hardware limits
// so that a policy that pushes against them is stopped by the software, not by the controller's fault.
//
// Pipeline, once per policy command (≈ 5 Hz):
//   v = limit_velocity(policy_output, previous_v, interpolator.position_at(now), command_period, limits);
//   interpolator.set_command(v, now);
#include "core/config.h"
#include "deploy/rm75_kinematics.h"
#include "deploy/types.h"

namespace wm::deploy {

struct MotionLimits {
  static constexpr double kDefaultPositionMarginDeg = 5;
  static constexpr double kDefaultSpeedFraction = 0.5;
  static constexpr double kDefaultMaxAccel = 2.0;  // rad/s²
  static constexpr double kDefaultMaxStepDeg = 10;

  JointVector lower{}, upper{};  // rad, a sub-range of the hardware range
  JointVector max_speed{};       // rad/s
  JointVector max_accel{};       // rad/s²
  // The most any joint may move between two successive streamed targets (deg); it only engages after a
  // gap in the target stream, as max_speed / 30 Hz is well below it.
  double max_step_deg = kDefaultMaxStepDeg;

  // The RM75 defaults: hardware range minus 5° on each side, half the rated speeds, 2 rad/s² for every
  // joint, 10° per target.
  MotionLimits() : MotionLimits(rm75_limits()) {}
  // Throws std::invalid_argument when the margin leaves no range or a fraction/limit is not positive.
  explicit MotionLimits(const JointLimits& hardware, double position_margin_deg = kDefaultPositionMarginDeg,
                        double speed_fraction = kDefaultSpeedFraction,
                        double max_accel_rad_s2 = kDefaultMaxAccel, double max_step_deg = kDefaultMaxStepDeg);
};

// Every key optional (defaults above), unknown keys are errors:
// {"position_margin_deg": 5, "speed_fraction": 0.5, "max_accel": 2.0, "max_step_deg": 10}
// "max_accel" is one value in rad/s² for every joint.
MotionLimits parse_motion_limits(ConfigReader& reader, const JointLimits& hardware = rm75_limits());

// Whether every element is a finite number. limit_velocity throws on non-finite input instead, so a
// caller that wants to drop a bad policy output silently (and stop) tests with this first.
bool all_finite(const JointVector& v);

// The velocity command (rad/s) to send instead of `requested`, applying in this order:
//  1. speed: if any joint exceeds max_speed, the WHOLE vector is scaled down by one factor so the direction
//     of motion in joint space is kept (servoing relies on the direction; clamping joints independently
//     would bend the path);
//  2. acceleration: the change from `previous_command` is scaled down uniformly (again keeping its
//     direction) so that no joint changes by more than max_accel·dt;
//  3. position: each joint moving toward a limit is clamped INDEPENDENTLY to the largest speed v with
//       travel + v² / (2·max_accel) <= d,   d = distance (rad) from q to that limit (0 when outside),
//     where travel is what the joint covers in the next period while the interpolator blends from its
//     previous command p to v ((p + v)/2 · dt when slowing down, v · dt when speeding up). The joint can
//     then always brake at max_accel at the following commands: a joint approaching its limit decelerates to
//     0 at the limit and never crosses it (q + v·dt stays inside). The model assumes the interpolator's
//     blend_s <= dt; the interpolator's own range clamp is the backstop otherwise. Only the offending joints
//     are clamped, so one joint at its limit does not freeze the others. This rule overrides the
//     acceleration limit (only when braking at max_accel can no longer stop in time, e.g. after the limits
//     changed): staying inside the range matters more than smoothness. Motion away from a limit is free.
// `q` (rad) is the position the command will be integrated from: JointInterpolator::position_at(now), not
// the lagging measurement (nor the last sent target, up to a tick behind). `dt` (s) is the command period,
// e.g. 0.2 at 5 Hz. Throws std::invalid_argument on any non-finite element or a dt that is not positive and
// finite.
JointVector limit_velocity(const JointVector& requested, const JointVector& previous_command,
                           const JointVector& q, double dt, const MotionLimits& limits);

}  // namespace wm::deploy
