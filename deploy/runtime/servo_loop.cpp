#include "deploy/runtime/servo_loop.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <stdexcept>
#include <thread>

namespace wm::deploy {

namespace {

constexpr double kDeg = 180.0 / 3.14159265358979323846;

double ms_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
}

}  // namespace

const char* stop_cause_name(StopCause c) {
  switch (c) {
    case StopCause::kInterrupted:
      return "interrupted";
    case StopCause::kObserver:
      return "observer";
    case StopCause::kDuration:
      return "duration";
    case StopCause::kNoFrame:
      return "no_frame";
    case StopCause::kStaleFrame:
      return "stale_frame";
    case StopCause::kTargetLost:
      return "target_lost";
    case StopCause::kDriverFault:
      return "driver_fault";
    case StopCause::kNonFinite:
      return "non_finite_output";
    case StopCause::kJointLimit:
      return "joint_limit";
  }
  return "unknown";
}

bool is_safety_stop(StopCause c) {
  return c != StopCause::kInterrupted && c != StopCause::kObserver && c != StopCause::kDuration;
}

ServoConfig parse_servo_config(ConfigReader& r) {
  ServoConfig c;
  c.control_period_s = r.number_in("control_period_s", 0.01, 10.0, c.control_period_s);
  c.max_duration_s = r.number_in("max_duration_s", 0.0, 1e7, c.max_duration_s);
  c.max_cycles = r.integer_in("max_cycles", 0, int64_t(1) << 40, c.max_cycles);
  ConfigReader gain = r.child("gain", true);
  c.gain = parse_gain_config(gain);
  ConfigReader limits = r.child("limits", true);
  c.limits = parse_motion_limits(limits);
  ConfigReader interp = r.child("interpolator", true);
  c.interpolator = parse_interpolator_options(interp);
  c.interpolator_thread = r.boolean("interpolator_thread", c.interpolator_thread);
  ConfigReader s = r.child("safety", true);
  c.safety.max_frame_age_s = s.number_in("max_frame_age_s", 1e-3, 1e3, c.safety.max_frame_age_s);
  c.safety.lost_target_s = s.number_in("lost_target_s", 0.0, 1e3, c.safety.lost_target_s);
  c.safety.limit_tolerance_deg = s.number_in("limit_tolerance_deg", 0.0, 90.0, c.safety.limit_tolerance_deg);
  s.finish();
  r.finish();
  return c;
}

ServoLoop::ServoLoop(const ServoConfig& cfg, const FrozenModel& model, ServoPerception& perception,
                     Camera& camera, Robot& robot, Clock& clock)
    : cfg_(cfg),
      owned_controller_(
          std::make_unique<LearnedController>(model, perception, cfg.gain, cfg.control_period_s)),
      controller_(*owned_controller_),
      camera_(camera),
      robot_(robot),
      clock_(clock),
      interpolator_(cfg.limits, cfg.interpolator) {}

ServoLoop::ServoLoop(const ServoConfig& cfg, VisualController& controller, Camera& camera, Robot& robot,
                     Clock& clock)
    : cfg_(cfg),
      controller_(controller),
      camera_(camera),
      robot_(robot),
      clock_(clock),
      interpolator_(cfg.limits, cfg.interpolator) {}

void ServoLoop::write_log(const CycleRecord& r) {
  if (!log_) return;
  int n = 0;
  if (r.update) {
    const PolicyUpdate& u = *r.update;
    n = std::snprintf(
        line_, sizeof line_,
        "{\"cycle\":%lld,\"t\":%.4f,\"frame_stamp\":%.4f,\"reliable\":%s,\"d_hat\":%.6g,"
        "\"gain\":%.4g,\"e_hat\":[%.5g,%.5g,%.5g,%.5g],\"ms\":{\"grab\":%.3f,\"perception\":%.3f,"
        "\"adapter\":%.3f,\"encoder\":%.3f,\"policy\":%.3f,\"cycle\":%.3f},\"q\":[",
        (long long)r.cycle, r.t, r.frame_stamp, r.reliable ? "true" : "false", u.d_hat, u.gain, u.e_hat[0],
        u.e_hat[1], u.e_hat[2], u.e_hat[3], r.grab_ms, r.perception_ms, u.adapter_ms, u.encoder_ms,
        u.policy_ms, r.cycle_ms);
  } else {
    // A baseline: its own progress signal (NaN is written as null), no model split.
    const bool finite = std::isfinite(r.progress);
    n = std::snprintf(line_, sizeof line_,
                      "{\"cycle\":%lld,\"t\":%.4f,\"frame_stamp\":%.4f,\"reliable\":%s,\"method\":\"%s\","
                      "\"progress\":%.6g%s,\"ms\":{\"grab\":%.3f,\"perception\":%.3f,\"control\":%.3f,"
                      "\"cycle\":%.3f},\"q\":[",
                      (long long)r.cycle, r.t, r.frame_stamp, r.reliable ? "true" : "false",
                      controller_.name(), finite ? r.progress : 0.0,
                      finite ? "" : ",\"progress_valid\":false", r.grab_ms, r.perception_ms, r.model_ms,
                      r.cycle_ms);
  }
  auto vec = [&](const JointVector& v, const char* tail) {
    for (int j = 0; j < kJoints && n < int(sizeof line_) - 32; ++j)
      n += std::snprintf(line_ + n, sizeof line_ - size_t(n), "%s%.6f", j ? "," : "", v[size_t(j)]);
    n += std::snprintf(line_ + n, sizeof line_ - size_t(n), "%s", tail);
  };
  if (r.update) {
    vec(r.q, "],\"action\":[");
    vec(r.update->action, "],\"command\":[");
  } else {
    vec(r.q, "],\"command\":[");
  }
  vec(r.command, "]}\n");
  std::fputs(line_, log_);
}

bool ServoLoop::control_cycle(double now, ServoOutcome& out, const Observer& observer) {
  const auto t_cycle = std::chrono::steady_clock::now();
  auto stop = [&](StopCause cause, const std::string& why) {
    out.cause = cause;
    out.reason = why;
    return false;
  };
  CycleRecord& r = record_;
  r.cycle = cycle_;
  r.t = now;
  auto t0 = std::chrono::steady_clock::now();
  if (!camera_.grab(frame_)) return stop(StopCause::kNoFrame, "the camera delivered no frame");
  r.grab_ms = ms_since(t0);
  if (controller_.needs_depth() && frame_.depth.empty())
    return stop(StopCause::kNoFrame,
                std::string(controller_.name()) + " needs a depth image and the camera delivers RGB only");
  r.frame_stamp = frame_.stamp;
  const double age = now - frame_.stamp;
  if (!(age <= cfg_.safety.max_frame_age_s))
    return stop(StopCause::kStaleFrame, "stale frame: " + std::to_string(age) + " s old (limit " +
                                            std::to_string(cfg_.safety.max_frame_age_s) + " s)");
  RobotState state;
  try {
    std::lock_guard<std::mutex> lock(robot_mutex_);
    state = robot_.read_state();
  } catch (const std::exception& e) {
    return stop(StopCause::kDriverFault, std::string("driver fault: ") + e.what());
  }
  if (!state.ok) return stop(StopCause::kDriverFault, "driver fault: " + state.error);
  if (!all_finite(state.q)) return stop(StopCause::kDriverFault, "driver fault: non-finite joint state");
  const double tol = cfg_.safety.limit_tolerance_deg / kDeg;
  for (int j = 0; j < kJoints; ++j) {
    const double q = state.q[size_t(j)], lo = cfg_.limits.lower[size_t(j)], hi = cfg_.limits.upper[size_t(j)];
    if (q < lo - tol || q > hi + tol)
      return stop(StopCause::kJointLimit, "joint " + std::to_string(j + 1) + " at " +
                                              std::to_string(q * kDeg) + "°, outside the safe range [" +
                                              std::to_string(lo * kDeg) + ", " + std::to_string(hi * kDeg) +
                                              "]°");
  }
  r.q = state.q;

  t0 = std::chrono::steady_clock::now();
  const ControlUpdate* u = nullptr;
  try {
    // The keyframe interval and the joint displacement are timed on the loop clock, where q was read.
    u = &controller_.update(frame_, state.q, now);
  } catch (const std::exception& e) {
    return stop(StopCause::kNoFrame,
                std::string(controller_.name()) + " could not process the frame: " + e.what());
  }
  const double update_ms = ms_since(t0);
  r.perception_ms = u->perception_ms;
  r.model_ms = update_ms - u->perception_ms;
  r.reliable = u->reliable;
  r.progress = u->progress;
  r.update = u->policy;
  if (r.reliable) {
    last_reliable_t_ = now;
  } else if (now - last_reliable_t_ > cfg_.safety.lost_target_s) {
    return stop(StopCause::kTargetLost, "target lost for " + std::to_string(now - last_reliable_t_) +
                                            " s (limit " + std::to_string(cfg_.safety.lost_target_s) + " s)");
  }
  if (!all_finite(u->velocity) || (u->policy && !std::isfinite(u->policy->d_hat)))
    return stop(StopCause::kNonFinite, u->policy
                                           ? "non-finite model output (policy action or predicted error)"
                                           : std::string("non-finite command from ") + controller_.name());
  command_ = limit_velocity(u->velocity, command_, interpolator_.position_at(now), cfg_.control_period_s,
                            cfg_.limits);
  interpolator_.set_command(command_, now);
  r.command = command_;
  r.cycle_ms = ms_since(t_cycle);
  write_log(r);
  ++cycle_;
  if (observer && !observer(frame_, r)) return stop(StopCause::kObserver, "stopped by the observer");
  return true;
}

bool ServoLoop::tick(double now, JointVector& target, int64_t& sent, std::string& error) {
  if (!interpolator_.tick(now, target)) return true;
  try {
    std::lock_guard<std::mutex> lock(robot_mutex_);
    robot_.send_joint_targets(target);
    ++sent;
  } catch (const std::exception& e) {
    error = e.what();
    return false;
  }
  return true;
}

ServoOutcome ServoLoop::run(const std::atomic<bool>& interrupt, const Observer& observer) {
  ServoOutcome out;
  const double t0 = clock_.now();
  bool running = true;
  RobotState state;
  try {
    state = robot_.read_state();
  } catch (const std::exception& e) {
    state.ok = false, state.error = e.what();
  }
  if (!state.ok) {
    out.cause = StopCause::kDriverFault;
    out.reason = "driver fault before the start: " + state.error;
    running = false;
  } else {
    interpolator_.reset(state.q, t0);
    controller_.start(t0);
    command_.fill(0);
    last_reliable_t_ = t0;
    cycle_ = 0;
  }
  double next_control = t0, next_tick = t0 + cfg_.interpolator.min_period_s;
  JointVector target{};
  std::string tick_error;
  std::atomic<bool> ticker_stop{false}, ticker_failed{false};
  std::thread ticker;
  if (running && cfg_.interpolator_thread) {
    ticker = std::thread([&] {
      JointVector t{};
      int64_t sent = 0;
      double next = clock_.now() + cfg_.interpolator.min_period_s;
      while (!ticker_stop.load()) {
        clock_.sleep_until(next);
        const double now = clock_.now();
        const int64_t before = sent;
        if (!tick(now, t, sent, tick_error)) {
          ticker_failed.store(true);
          break;
        }
        // The next target is due a full period after this one was sent (the interpolator refuses earlier
        // ones); when this wake came too early, retry shortly.
        next = now + (sent > before ? cfg_.interpolator.min_period_s : 1e-3);
      }
      out.targets_sent = sent;  // read after join()
    });
  }
  while (running) {
    if (interrupt.load()) {
      out.cause = StopCause::kInterrupted, out.reason = "interrupted";
      break;
    }
    if (ticker_failed.load()) {
      out.cause = StopCause::kDriverFault, out.reason = "driver fault: " + tick_error;
      break;
    }
    double now = clock_.now();
    if ((cfg_.max_duration_s > 0 && now - t0 >= cfg_.max_duration_s) ||
        (cfg_.max_cycles > 0 && cycle_ >= cfg_.max_cycles)) {
      out.cause = StopCause::kDuration, out.reason = "duration reached";
      break;
    }
    if (now >= next_control) {
      if (!control_cycle(now, out, observer)) break;
      // Late cycles are not made up: the next one comes a full period after this one.
      next_control = std::max(next_control + cfg_.control_period_s, now + 0.5 * cfg_.control_period_s);
    }
    if (cfg_.interpolator_thread) {
      clock_.sleep_until(next_control);
      continue;
    }
    now = clock_.now();
    if (now >= next_tick) {
      if (!tick(now, target, out.targets_sent, out.reason)) {
        out.cause = StopCause::kDriverFault, out.reason = "driver fault: " + out.reason;
        break;
      }
      next_tick = now + cfg_.interpolator.min_period_s;
    }
    clock_.sleep_until(std::min(next_control, next_tick));
  }
  if (ticker.joinable()) {
    ticker_stop.store(true);
    ticker.join();
  }
  interpolator_.stop();
  robot_.stop();
  out.cycles = cycle_;
  out.t_end = clock_.now();
  return out;
}

}  // namespace wm::deploy
