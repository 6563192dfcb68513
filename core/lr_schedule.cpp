#include "core/lr_schedule.h"

#include <cmath>
#include <numbers>
#include <stdexcept>
#include <string>

namespace wm {

WarmupCosineSchedule::WarmupCosineSchedule(double base_lr, int64_t warmup_steps, int64_t total_steps,
                                           double min_lr)
    : base_lr_(base_lr), min_lr_(min_lr), warmup_(warmup_steps), total_(total_steps) {
  const std::string args = "(base_lr " + std::to_string(base_lr) + ", warmup_steps " +
                           std::to_string(warmup_steps) + ", total_steps " + std::to_string(total_steps) +
                           ", min_lr " + std::to_string(min_lr) + ")";
  if (!(std::isfinite(base_lr) && base_lr >= 0))
    throw std::invalid_argument("WarmupCosineSchedule: base_lr must be finite and >= 0 " + args);
  if (!(min_lr >= 0 && min_lr <= base_lr))
    throw std::invalid_argument("WarmupCosineSchedule: min_lr must lie in [0, base_lr] " + args);
  if (warmup_steps < 0 || total_steps < 0 || warmup_steps > total_steps)
    throw std::invalid_argument("WarmupCosineSchedule: need 0 <= warmup_steps <= total_steps " + args);
}

double WarmupCosineSchedule::lr_at(int64_t step) const {
  if (step < 0)
    throw std::invalid_argument("WarmupCosineSchedule::lr_at: negative step " + std::to_string(step));
  if (step < warmup_) return base_lr_ * double(step + 1) / double(warmup_);
  if (step >= total_) return min_lr_;
  const double progress = double(step - warmup_) / double(total_ - warmup_);
  return min_lr_ + (base_lr_ - min_lr_) * 0.5 * (1.0 + std::cos(std::numbers::pi * progress));
}

}  // namespace wm
