#pragma once
// Time source. The same control and collection code runs on wall time with a real arm, and on simulated
// time (sleep_until jumps ahead instantly) with the simulator, so it runs faster than real time.
#include <chrono>
#include <thread>

namespace wm::deploy {

class Clock {
 public:
  virtual ~Clock() = default;
  virtual double now() const = 0;  // seconds
  virtual void sleep_until(double t) = 0;
};

class WallClock : public Clock {
 public:
  double now() const override {
    return std::chrono::duration<double>(std::chrono::steady_clock::now() - start_).count();
  }
  void sleep_until(double t) override {
    double d = t - now();
    if (d > 0) std::this_thread::sleep_for(std::chrono::duration<double>(d));
  }

 private:
  std::chrono::steady_clock::time_point start_ = std::chrono::steady_clock::now();
};

class SimClock : public Clock {
 public:
  explicit SimClock(double start = 0) : t_(start) {}
  double now() const override { return t_; }
  void sleep_until(double t) override {
    if (t > t_) t_ = t;
  }
  // Restarts simulated time (e.g. at each data-collection trajectory, so every trajectory sees the
  // same time values and its floating-point results do not depend on what ran before).
  void reset(double t = 0) { t_ = t; }

 private:
  double t_;
};

}  // namespace wm::deploy
