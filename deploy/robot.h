#pragma once
// The robot interface every consumer uses: the data collector, the runtime and the evaluation, with the
// simulator and the RealMan driver behind it.
#include <string>

#include "deploy/types.h"

namespace wm::deploy {

struct RobotState {
  double stamp = 0;  // seconds on the robot's clock
  JointVector q{}, dq{};
  bool ok = true;  // false after a fault; `error` says why
  std::string error;
};

class Robot {
 public:
  virtual ~Robot() = default;
  virtual RobotState read_state() = 0;
  // Streams one joint-position target (rad). There is no velocity command: callers integrate velocities.
  virtual void send_joint_targets(const JointVector& q) = 0;
  // Stops motion now (holds the current position).
  virtual void stop() = 0;
};

}  // namespace wm::deploy
