#include "deploy/sim/sim_robot.h"

#include <algorithm>
#include <cmath>
#include <stdexcept>

namespace wm::deploy {

SimRobot::SimRobot(const SimRobotConfig& cfg, Clock& clock, const JointVector& q0)
    : cfg_(cfg), clock_(clock), limits_(rm75_limits()), t_(clock.now()) {
  if (!(cfg.tau > 0) || !(cfg.latency >= 0) || !(cfg.substep > 0) || !(cfg.speed_scale > 0))
    throw std::invalid_argument("SimRobot: tau, substep and speed_scale must be positive, latency >= 0");
  reset(q0);
}

void SimRobot::reset(const JointVector& q) {
  if (!within_limits(q, limits_))
    throw std::invalid_argument("SimRobot::reset: configuration outside joint limits");
  q_ = target_ = q;
  dq_.fill(0);
  pending_.clear();
  t_ = clock_.now();
}

void SimRobot::advance_to(double t) {
  while (t_ < t) {
    double h = std::min(cfg_.substep, t - t_);
    while (!pending_.empty() && pending_.front().first <= t_) {
      target_ = pending_.front().second;
      pending_.pop_front();
    }
    for (int i = 0; i < kJoints; ++i) {
      double vmax = limits_.max_speed[i] * cfg_.speed_scale;
      double v = std::clamp((target_[i] - q_[i]) / cfg_.tau, -vmax, vmax);
      double next = std::clamp(q_[i] + v * h, limits_.lower[i], limits_.upper[i]);
      dq_[i] = (next - q_[i]) / h;
      q_[i] = next;
    }
    t_ += h;
  }
}

RobotState SimRobot::read_state() {
  advance_to(clock_.now());
  RobotState s;
  s.stamp = t_;
  s.q = q_;
  s.dq = dq_;
  return s;
}

void SimRobot::send_joint_targets(const JointVector& q) {
  advance_to(clock_.now());
  for (double v : q)
    if (!std::isfinite(v)) throw std::invalid_argument("SimRobot: non-finite joint target");
  pending_.emplace_back(t_ + cfg_.latency, q);
}

void SimRobot::stop() {
  advance_to(clock_.now());
  pending_.clear();
  target_ = q_;
}

}  // namespace wm::deploy
