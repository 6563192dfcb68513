#include "deploy/runtime/motion_limits.h"

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <string>

namespace wm::deploy {
namespace {

constexpr double kDeg = M_PI / 180.0;

void require_finite(const JointVector& v, const char* what) {
  for (int i = 0; i < kJoints; ++i)
    if (!std::isfinite(v[i]))
      throw std::invalid_argument(std::string("limit_velocity: ") + what + " joint " + std::to_string(i + 1) +
                                  " is " + std::to_string(v[i]));
}

// The largest speed v >= 0 toward a limit `distance` rad away such that
//   travel(v) + v² / (2·accel) <= distance,
// where travel(v) is the distance covered during the next command period while the interpolator blends
// from the previous speed p (toward the limit, may be negative) to v: (p + v)/2 · dt when slowing down (a
// linear blend over at most dt), v · dt when speeding up (v is never exceeded). v² / (2·accel) is the
// distance to brake from v afterwards at the acceleration limit. Both terms grow with v, so the condition
// has one largest solution; with it, braking at accel is always possible at the next command.
double stoppable_speed(double distance, double p, double dt, double accel) {
  // Speeding up (v >= p): v·dt + v²/(2a) = d.
  const double speeding_up = accel * (-dt + std::sqrt(dt * dt + 2 * distance / accel));
  if (p <= 0 || p * dt + p * p / (2 * accel) <= distance) return speeding_up;
  // Slowing down (v < p): (p + v)/2·dt + v²/(2a) = d. With no solution even v = 0 overshoots, so brake
  // fully and let the interpolator's range clamp end the motion at the limit.
  const double rest = distance - p * dt / 2;
  if (rest <= 0) return 0;
  return accel * (-dt / 2 + std::sqrt(dt * dt / 4 + 2 * rest / accel));
}

}  // namespace

MotionLimits::MotionLimits(const JointLimits& hardware, double position_margin_deg, double speed_fraction,
                           double max_accel_rad_s2, double step_deg)
    : max_step_deg(step_deg) {
  if (!(position_margin_deg >= 0))
    throw std::invalid_argument("MotionLimits: position margin " + std::to_string(position_margin_deg) +
                                "° must be >= 0");
  if (!(speed_fraction > 0 && speed_fraction <= 1))
    throw std::invalid_argument("MotionLimits: speed fraction " + std::to_string(speed_fraction) +
                                " must lie in (0, 1]");
  if (!(max_accel_rad_s2 > 0 && std::isfinite(max_accel_rad_s2)))
    throw std::invalid_argument("MotionLimits: max accel " + std::to_string(max_accel_rad_s2) +
                                " rad/s² must be positive");
  if (!(max_step_deg > 0 && std::isfinite(max_step_deg)))
    throw std::invalid_argument("MotionLimits: max step " + std::to_string(max_step_deg) +
                                "° must be positive");
  const double margin = position_margin_deg * kDeg;
  for (int i = 0; i < kJoints; ++i) {
    lower[i] = hardware.lower[i] + margin;
    upper[i] = hardware.upper[i] - margin;
    if (!(lower[i] < upper[i]))
      throw std::invalid_argument("MotionLimits: a margin of " + std::to_string(position_margin_deg) +
                                  "° leaves no range for joint " + std::to_string(i + 1));
    max_speed[i] = hardware.max_speed[i] * speed_fraction;
    max_accel[i] = max_accel_rad_s2;
  }
}

MotionLimits parse_motion_limits(ConfigReader& r, const JointLimits& hardware) {
  // The ranges reject values that are legal numbers but unsafe or meaningless for a 7-DoF arm at 30 Hz.
  const double margin =
      r.number_in("position_margin_deg", 0.0, 45.0, MotionLimits::kDefaultPositionMarginDeg);
  const double fraction = r.number_in("speed_fraction", 0.01, 1.0, MotionLimits::kDefaultSpeedFraction);
  const double accel = r.number_in("max_accel", 0.01, 50.0, MotionLimits::kDefaultMaxAccel);
  const double step = r.number_in("max_step_deg", 0.1, 45.0, MotionLimits::kDefaultMaxStepDeg);
  r.finish();
  try {
    return MotionLimits(hardware, margin, fraction, accel, step);
  } catch (const std::invalid_argument& e) {
    throw ConfigError(r.where() + ": " + e.what());
  }
}

bool all_finite(const JointVector& v) {
  return std::all_of(v.begin(), v.end(), [](double x) { return std::isfinite(x); });
}

JointVector limit_velocity(const JointVector& requested, const JointVector& previous_command,
                           const JointVector& q, double dt, const MotionLimits& limits) {
  require_finite(requested, "requested velocity");
  require_finite(previous_command, "previous command");
  require_finite(q, "position");
  if (!(dt > 0 && std::isfinite(dt)))
    throw std::invalid_argument("limit_velocity: dt " + std::to_string(dt) + " s must be positive");

  // 1. Speed: one factor for the whole vector, so the direction survives.
  auto speed_scale = [&](const JointVector& v) {
    double s = 1;
    for (int i = 0; i < kJoints; ++i)
      if (std::abs(v[i]) > limits.max_speed[i]) s = std::min(s, limits.max_speed[i] / std::abs(v[i]));
    return s;
  };
  JointVector v = requested;
  const double s_speed = speed_scale(v);
  for (double& x : v) x *= s_speed;

  // 2. Acceleration: one factor for the change, so the velocity moves along a straight line from the
  // previous command toward the requested one.
  double s_accel = 1;
  for (int i = 0; i < kJoints; ++i) {
    const double change = std::abs(v[i] - previous_command[i]);
    const double allowed = limits.max_accel[i] * dt;
    if (change > allowed) s_accel = std::min(s_accel, allowed / change);
  }
  for (int i = 0; i < kJoints; ++i) v[i] = previous_command[i] + s_accel * (v[i] - previous_command[i]);
  // A previous command above the speed limit (limits changed since) makes the blend exceed it too.
  const double s_again = speed_scale(v);
  for (double& x : v) x *= s_again;

  // 3. Position: per joint, the fastest speed toward the limit from which it still stops at the limit.
  for (int i = 0; i < kJoints; ++i) {
    if (v[i] == 0) continue;
    const double toward = std::abs(v[i]);
    const double distance = std::max(0.0, v[i] > 0 ? limits.upper[i] - q[i] : q[i] - limits.lower[i]);
    const double allowed =
        stoppable_speed(distance, std::copysign(1.0, v[i]) * previous_command[i], dt, limits.max_accel[i]);
    if (toward > allowed) v[i] = std::copysign(allowed, v[i]);
  }
  return v;
}

}  // namespace wm::deploy
