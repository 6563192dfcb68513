#pragma once
// Turns the policy's joint-velocity command (≈ 5 Hz) into a stream of joint-position targets (up to 30 Hz),
// since the robot only takes position targets.
//
// Between two commands the velocity used for integration blends linearly from the velocity in use when the
// new command arrived to the new command over `blend_s` (then holds it), so the targets have no step in
// velocity; the integration of that piecewise-linear velocity is exact, not sampled at the ticks.
//
// Hard invariants, whatever the commands and the tick timing:
//  * a target never leaves [lower, upper]; a joint that starts outside (reset() from a measured position
//    outside the safe sub-range) is not pulled in, it only may not move further out;
//  * no joint moves more than max_step_deg between successive targets. When this engages (after a gap in
//    the ticks), the motion that did not fit is dropped, not caught up later, and step_clamp_count() grows.
// The velocity command itself is expected to come through limit_velocity() (motion_limits.h); the
// interpolator does not re-apply the speed or acceleration limits.
//
// Thread safety: every public member takes one internal std::mutex, so the control thread may call
// set_command()/stop() while an interpolator thread calls tick(). Neither allocates on the heap (the state is
// plain arrays; locking a std::mutex does not allocate), except on error paths that throw.
#include <cstdint>
#include <mutex>

#include "core/config.h"
#include "deploy/runtime/motion_limits.h"
#include "deploy/types.h"

namespace wm::deploy {

struct InterpolatorOptions {
  double blend_s = 0.2;            // s, the ramp from the old to the new velocity; ≈ one command period
  double min_period_s = 1.0 / 30;  // s, the shortest time between two sent targets
};

// Every key optional: {"blend_s": 0.2, "min_period_s": 0.0333}
InterpolatorOptions parse_interpolator_options(ConfigReader& reader);

class JointInterpolator {
 public:
  // Throws std::invalid_argument when blend_s or min_period_s is negative or not finite.
  explicit JointInterpolator(const MotionLimits& limits, const InterpolatorOptions& options = {});

  // Starts from the measured position (rad) at time `now` (s) with zero velocity. That position counts as the
  // last sent target: the robot is there. Throws std::invalid_argument on a non-finite position.
  void reset(const JointVector& q_measured, double now);

  // The new velocity command (rad/s) at time `now` (s). A non-finite command is refused: the interpolator
  // stops (as stop()) and std::invalid_argument is thrown, because continuing on the previous command would
  // keep the arm moving on a stale policy output. Throws std::logic_error before reset().
  void set_command(const JointVector& velocity, double now);

  // Advances to `now` (s). Returns false (nothing to send) when called less than min_period_s (less 1 µs of
  // rounding slack) after the last sent target, or when `now` is earlier than it; otherwise writes the next
  // target (rad) and returns true.
  // After stop() it keeps returning the held target. Throws std::logic_error before reset().
  bool tick(double now, JointVector& target_out);

  // Zero velocity now, no ramp: holds the last sent target (motion integrated but not yet sent is dropped).
  void stop();

  JointVector last_target() const;  // rad, the last sent target (or the reset position)
  // rad, where the integration stands at `now` (not necessarily sent yet): the `q` to pass to limit_velocity
  // when a command is computed at `now`. The last target lags it by up to a tick, enough to overshoot the
  // braking distance near a limit.
  JointVector position_at(double now) const;
  JointVector velocity_at(double now) const;  // rad/s, the ramped velocity in use at `now`
  int64_t step_clamp_count() const;           // ticks on which the max_step_deg bound engaged
  const MotionLimits& limits() const { return limits_; }
  const InterpolatorOptions& options() const { return options_; }

 private:
  // These expect mutex_ held.
  void integrate_to(double now);
  JointVector position_at_locked(double now) const;
  JointVector velocity_at_locked(double now) const;
  void stop_locked();

  const MotionLimits limits_;
  const InterpolatorOptions options_;
  const double max_step_rad_;

  mutable std::mutex mutex_;
  bool initialised_ = false;
  // The velocity ramp: ramp_from_ at ramp_start_ blending to ramp_to_ by ramp_start_ + blend_s.
  JointVector ramp_from_{}, ramp_to_{};
  double ramp_start_ = 0;
  // The integrated (continuous) position and the time it is integrated up to.
  JointVector position_{};
  double integrated_until_ = 0;
  JointVector last_sent_{};
  double last_sent_time_ = 0;
  int64_t step_clamps_ = 0;
};

}  // namespace wm::deploy
