#include "deploy/runtime/joint_interpolator.h"

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <string>

namespace wm::deploy {
namespace {

constexpr double kDeg = M_PI / 180.0;
// Slack on min_period_s (s): ticks scheduled exactly one period apart must not be refused because the two
// times, computed separately, differ by a rounding error.
constexpr double kPeriodSlack = 1e-6;

}  // namespace

InterpolatorOptions parse_interpolator_options(ConfigReader& r) {
  InterpolatorOptions o;
  o.blend_s = r.number_in("blend_s", 0.0, 2.0, o.blend_s);
  o.min_period_s = r.number_in("min_period_s", 0.0, 1.0, o.min_period_s);
  r.finish();
  return o;
}

JointInterpolator::JointInterpolator(const MotionLimits& limits, const InterpolatorOptions& options)
    : limits_(limits), options_(options), max_step_rad_(limits.max_step_deg * kDeg) {
  if (!(options.blend_s >= 0 && std::isfinite(options.blend_s)))
    throw std::invalid_argument("JointInterpolator: blend_s " + std::to_string(options.blend_s) +
                                " s must be >= 0");
  if (!(options.min_period_s >= 0 && std::isfinite(options.min_period_s)))
    throw std::invalid_argument("JointInterpolator: min_period_s " + std::to_string(options.min_period_s) +
                                " s must be >= 0");
  if (!(max_step_rad_ > 0 && std::isfinite(max_step_rad_)))
    throw std::invalid_argument("JointInterpolator: max_step_deg " + std::to_string(limits.max_step_deg) +
                                " must be positive");
}

void JointInterpolator::reset(const JointVector& q_measured, double now) {
  for (int i = 0; i < kJoints; ++i)
    if (!std::isfinite(q_measured[i]))
      throw std::invalid_argument("JointInterpolator::reset: measured joint " + std::to_string(i + 1) +
                                  " is " + std::to_string(q_measured[i]));
  if (!std::isfinite(now)) throw std::invalid_argument("JointInterpolator::reset: time is not finite");
  std::lock_guard lock(mutex_);
  initialised_ = true;
  ramp_from_.fill(0);
  ramp_to_.fill(0);
  ramp_start_ = integrated_until_ = last_sent_time_ = now;
  position_ = last_sent_ = q_measured;
  step_clamps_ = 0;
}

void JointInterpolator::set_command(const JointVector& velocity, double now) {
  std::lock_guard lock(mutex_);
  if (!initialised_) throw std::logic_error("JointInterpolator::set_command before reset()");
  for (int i = 0; i < kJoints; ++i)
    if (!std::isfinite(velocity[i])) {
      stop_locked();
      throw std::invalid_argument("JointInterpolator::set_command: joint " + std::to_string(i + 1) +
                                  " velocity is " + std::to_string(velocity[i]) + " rad/s; stopped");
    }
  if (!std::isfinite(now)) {
    stop_locked();
    throw std::invalid_argument("JointInterpolator::set_command: time is not finite; stopped");
  }
  // Everything up to now moved under the old ramp; the new ramp starts from the velocity in use now, so the
  // velocity stays continuous. A command stamped before the last integration starts its ramp there.
  integrate_to(now);
  const double start = std::max(now, integrated_until_);
  ramp_from_ = velocity_at_locked(start);
  ramp_to_ = velocity;
  ramp_start_ = start;
}

bool JointInterpolator::tick(double now, JointVector& target_out) {
  std::lock_guard lock(mutex_);
  if (!initialised_) throw std::logic_error("JointInterpolator::tick before reset()");
  if (!(now - last_sent_time_ >= options_.min_period_s - kPeriodSlack)) return false;
  integrate_to(now);

  // Scale the whole step (not each joint) so a clamped step still points where the motion was going.
  JointVector target = position_;
  double scale = 1;
  for (int i = 0; i < kJoints; ++i) {
    const double step = std::abs(target[i] - last_sent_[i]);
    if (step > max_step_rad_) scale = std::min(scale, max_step_rad_ / step);
  }
  if (scale < 1) {
    ++step_clamps_;
    for (int i = 0; i < kJoints; ++i) target[i] = last_sent_[i] + scale * (target[i] - last_sent_[i]);
    // Drop what did not fit: catching up later would keep the arm jumping by max_step_deg per target.
    position_ = target;
  }
  last_sent_ = target;
  last_sent_time_ = now;
  target_out = target;
  return true;
}

void JointInterpolator::stop() {
  std::lock_guard lock(mutex_);
  stop_locked();
}

void JointInterpolator::stop_locked() {
  ramp_from_.fill(0);
  ramp_to_.fill(0);
  ramp_start_ = integrated_until_;
  position_ = last_sent_;
}

JointVector JointInterpolator::last_target() const {
  std::lock_guard lock(mutex_);
  return last_sent_;
}

JointVector JointInterpolator::position_at(double now) const {
  std::lock_guard lock(mutex_);
  return position_at_locked(now);
}

JointVector JointInterpolator::velocity_at(double now) const {
  std::lock_guard lock(mutex_);
  return velocity_at_locked(now);
}

int64_t JointInterpolator::step_clamp_count() const {
  std::lock_guard lock(mutex_);
  return step_clamps_;
}

JointVector JointInterpolator::velocity_at_locked(double now) const {
  const double progress = options_.blend_s > 0 ? std::clamp((now - ramp_start_) / options_.blend_s, 0.0, 1.0)
                                               : (now >= ramp_start_);
  JointVector v;
  for (int i = 0; i < kJoints; ++i) v[i] = ramp_from_[i] + progress * (ramp_to_[i] - ramp_from_[i]);
  return v;
}

void JointInterpolator::integrate_to(double now) {
  if (!(now > integrated_until_)) return;
  position_ = position_at_locked(now);
  integrated_until_ = now;
}

JointVector JointInterpolator::position_at_locked(double now) const {
  if (!(now > integrated_until_)) return position_;
  // ∫ progress dt from ramp_start_ to t, progress = clamp((t - ramp_start_) / blend_s, 0, 1): quadratic
  // during the blend, linear after it. ramp_start_ <= integrated_until_ always, so the interval lies after
  // the start.
  const double blend = options_.blend_s;
  auto progress_integral = [&](double t) {
    const double s = t - ramp_start_;
    if (s <= 0) return 0.0;
    if (s < blend) return s * s / (2 * blend);
    return s - blend / 2;
  };
  const double dt = now - integrated_until_;
  const double ramp_part = progress_integral(now) - progress_integral(integrated_until_);
  JointVector p;
  for (int i = 0; i < kJoints; ++i) {
    const double next = position_[i] + ramp_from_[i] * dt + (ramp_to_[i] - ramp_from_[i]) * ramp_part;
    // A joint outside the range (it started there) may stay where it is but not move further out.
    const double lo = std::min(limits_.lower[i], position_[i]);
    const double hi = std::max(limits_.upper[i], position_[i]);
    p[i] = std::clamp(next, lo, hi);
  }
  return p;
}

}  // namespace wm::deploy
