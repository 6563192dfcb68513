#pragma once
// Simulated RM75 behind the Robot interface. A streamed target reaches the joints after `latency`
// seconds; each joint then follows it with a first-order lag (time constant `tau`), its speed clamped to
// the joint's limit and its position to the joint range. Time comes from the shared Clock, so with a
// SimClock the arm moves as fast as the caller advances time.
#include <deque>

#include "deploy/clock.h"
#include "deploy/rm75_kinematics.h"
#include "deploy/robot.h"

namespace wm::deploy {

struct SimRobotConfig {
  double tau = 0.08;         // s, first-order lag of the joint servo
  double latency = 0.03;     // s, command transport + controller delay
  double substep = 0.002;    // s, integration step
  double speed_scale = 1.0;  // fraction of the rated joint speeds the simulated arm may use
};

class SimRobot : public Robot {
 public:
  SimRobot(const SimRobotConfig& cfg, Clock& clock, const JointVector& q0);
  RobotState read_state() override;
  void send_joint_targets(const JointVector& q) override;
  void stop() override;
  // Places the arm at q at rest (data collection moves between endpoints this way after settling).
  void reset(const JointVector& q);

 private:
  void advance_to(double t);
  SimRobotConfig cfg_;
  Clock& clock_;
  JointLimits limits_;
  JointVector q_{}, dq_{}, target_{};
  double t_;
  std::deque<std::pair<double, JointVector>> pending_;  // (time it takes effect, target)
};

}  // namespace wm::deploy
