#pragma once
// Learning-rate schedules, evaluated by step index so a resumed run only needs the step count.
#include <cstdint>

namespace wm {

// Linear warm-up, then half a cosine period down to min_lr, then constant min_lr.
// `step` is the 0-based index of the optimizer step about to be taken (call set_lr(lr_at(step)) before
// step()):
//   step < warmup_steps:           base_lr * (step + 1) / warmup_steps   (PyTorch LinearLR-style: the first
//                                  step already moves, the last warm-up step reaches base_lr)
//   warmup_steps <= step < total:  min_lr + (base_lr - min_lr) * (1 + cos(pi * (step - warmup) /
//                                  (total - warmup))) / 2
//   step >= total_steps:           min_lr
// Throws std::invalid_argument for negative counts, warmup_steps > total_steps, min_lr outside
// [0, base_lr], and (from lr_at) a negative step.
class WarmupCosineSchedule {
 public:
  WarmupCosineSchedule(double base_lr, int64_t warmup_steps, int64_t total_steps, double min_lr = 0);
  double lr_at(int64_t step) const;

  double base_lr() const { return base_lr_; }
  double min_lr() const { return min_lr_; }
  int64_t warmup_steps() const { return warmup_; }
  int64_t total_steps() const { return total_; }

 private:
  double base_lr_, min_lr_;
  int64_t warmup_, total_;
};

}  // namespace wm
