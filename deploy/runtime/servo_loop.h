#pragma once
// The runtime's control loop (SPEC §7): a policy update at ≈ 5 Hz from the latest frame and joint state,
// the interpolator streaming joint targets at up to 30 Hz in between, and the safety watchdogs. Everything
// runs on one Clock: with the simulator's SimClock the loop runs faster than real time and is deterministic;
// with a WallClock it sleeps between events. The controller sees the camera's RGB and the measured joints
// only; an observer (a closed-loop trial's external evaluator) may look at each frame but feeds nothing back
// except "stop".
#include <atomic>
#include <cstdio>
#include <functional>
#include <memory>
#include <mutex>
#include <string>

#include "core/config.h"
#include "deploy/camera.h"
#include "deploy/clock.h"
#include "deploy/robot.h"
#include "deploy/runtime/joint_interpolator.h"
#include "deploy/runtime/learned_controller.h"
#include "deploy/runtime/motion_limits.h"
#include "deploy/runtime/servo_controller.h"
#include "deploy/runtime/servo_perception.h"
#include "deploy/runtime/visual_controller.h"

namespace wm::deploy {

struct SafetyConfig {
  double max_frame_age_s = 0.5;      // a frame older than this at its control cycle stops the arm
  double lost_target_s = 3.0;        // the tracker unreliable for longer than this stops the arm
  double limit_tolerance_deg = 0.5;  // measured joints this far outside the safe range stop the arm
};

struct ServoConfig {
  double control_period_s = 0.2;  // policy updates (≈ 5 Hz)
  double max_duration_s = 0;      // 0 = until stopped
  int64_t max_cycles = 0;         // 0 = no limit
  GainConfig gain;
  MotionLimits limits;
  InterpolatorOptions interpolator;
  SafetyConfig safety;
  // Stream targets from a thread of their own, so a slow control cycle (perception takes tens of ms) does not
  // delay them. Wall-clock time only: the simulated clock is advanced by the loop itself.
  bool interpolator_thread = false;
};
// {"control_period_s", "max_duration_s", "max_cycles", "gain": {...}, "limits": {...},
//  "interpolator": {...}, "safety": {"max_frame_age_s", "lost_target_s", "limit_tolerance_deg"}}, all
//  optional.
ServoConfig parse_servo_config(ConfigReader& reader);

enum class StopCause {
  kInterrupted,  // SIGINT / the caller's flag
  kObserver,     // the observer asked (a trial's stopping supervisor)
  kDuration,     // max_duration_s or max_cycles reached
  kNoFrame,      // the camera delivered nothing (device error, end of a file)
  kStaleFrame,
  kTargetLost,
  kDriverFault,
  kNonFinite,
  kJointLimit,
};
const char* stop_cause_name(StopCause c);
// Whether the cause is a safety stop (as opposed to a requested end).
bool is_safety_stop(StopCause c);

struct CycleRecord {
  int64_t cycle = 0;
  double t = 0;            // s, clock time of the update
  double frame_stamp = 0;  // s
  bool reliable = false;   // the tracker's estimate
  JointVector q{};         // rad, measured
  JointVector command{};   // rad/s, after gain and limits
  double progress = 0;     // the controller's own progress signal (ControlUpdate::progress; d(ê) for WM-VS)
  const PolicyUpdate* update = nullptr;  // WM-VS only
  double grab_ms = 0, perception_ms = 0, model_ms = 0, cycle_ms = 0;
};

struct ServoOutcome {
  StopCause cause = StopCause::kDuration;
  std::string reason;  // one sentence a person can act on
  int64_t cycles = 0, targets_sent = 0;
  double t_end = 0;  // s
};

class ServoLoop {
 public:
  // WM-VS: a LearnedController of the model and perception, with cfg.gain.
  ServoLoop(const ServoConfig& cfg, const FrozenModel& model, ServoPerception& perception, Camera& camera,
            Robot& robot, Clock& clock);
  // Any controller (the baselines); cfg.gain is the learned controller's and unused here.
  ServoLoop(const ServoConfig& cfg, VisualController& controller, Camera& camera, Robot& robot, Clock& clock);
  // Optional per-cycle log, one JSON object per line (written with fprintf: no allocation per cycle).
  void set_log(std::FILE* log) { log_ = log; }
  // Runs until a stop; always ends with robot.stop(). The observer sees each control cycle's frame and
  // record and returns false to stop.
  using Observer = std::function<bool(const Frame&, const CycleRecord&)>;
  ServoOutcome run(const std::atomic<bool>& interrupt, const Observer& observer = {});

 private:
  // One policy update; false with `out` filled when it must stop.
  bool control_cycle(double now, ServoOutcome& out, const Observer& observer);
  void write_log(const CycleRecord& r);
  // Sends the interpolator's next target if one is due; false with `error` set when the driver fails.
  bool tick(double now, JointVector& target, int64_t& sent, std::string& error);

  ServoConfig cfg_;
  std::unique_ptr<LearnedController> owned_controller_;
  VisualController& controller_;
  Camera& camera_;
  Robot& robot_;
  Clock& clock_;
  JointInterpolator interpolator_;
  std::FILE* log_ = nullptr;
  std::mutex robot_mutex_;  // the control cycle reads the state while the interpolator thread sends
  Frame frame_;
  JointVector command_{};
  double last_reliable_t_ = 0;
  int64_t cycle_ = 0;
  CycleRecord record_;
  char line_[4096];
};

}  // namespace wm::deploy
