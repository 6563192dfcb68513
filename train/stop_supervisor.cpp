#include "train/stop_supervisor.h"

#include <cmath>
#include <stdexcept>
#include <string>

namespace wm::train {

std::string_view stop_reason_name(StopReason reason) {
  switch (reason) {
    case StopReason::kRunning:
      return "running";
    case StopReason::kTagErrorStalled:
      return "tag_error_stalled";
    case StopReason::kCornersMissing:
      return "corners_missing";
  }
  return "unknown";
}

StopSupervisor::StopSupervisor(StopSupervisorConfig config) : config_(config) {
  if (config.stall_updates < 1 || config.missing_frames < 1)
    throw std::invalid_argument("StopSupervisor: stall_updates " + std::to_string(config.stall_updates) +
                                " and missing_frames " + std::to_string(config.missing_frames) +
                                " must both be >= 1");
}

bool StopSupervisor::update(std::optional<double> tag_error) {
  if (stopped())
    throw std::logic_error("StopSupervisor::update: the trial already stopped at frame " +
                           std::to_string(updates_ - 1) + " (" + std::string(stop_reason_name(reason_)) +
                           ")");
  if (tag_error && !(std::isfinite(*tag_error) && *tag_error >= 0))
    throw std::invalid_argument("StopSupervisor::update: frame " + std::to_string(updates_) + " has E_tag " +
                                std::to_string(*tag_error) + "; expected a finite value >= 0 or nullopt");
  const int64_t frame = updates_++;
  if (tag_error) {
    last_valid_frame_ = frame;
    missing_run_ = 0;
    if (!best_tag_error_ || *tag_error < *best_tag_error_) {
      best_tag_error_ = *tag_error;
      stall_run_ = 0;
    } else {
      ++stall_run_;
    }
  } else {
    ++missing_run_;
    ++stall_run_;
  }
  if (missing_run_ >= config_.missing_frames)
    reason_ = StopReason::kCornersMissing;
  else if (stall_run_ >= config_.stall_updates)
    reason_ = StopReason::kTagErrorStalled;
  return stopped();
}

std::optional<int64_t> StopSupervisor::stop_frame() const {
  if (!stopped()) return std::nullopt;
  return updates_ - 1;
}

StopReplay replay_stop_supervisor(std::span<const double> tag_error, StopSupervisorConfig config) {
  StopSupervisor supervisor(config);
  for (const double e : tag_error) {
    if (supervisor.update(std::isnan(e) ? std::nullopt : std::optional<double>(e))) break;
  }
  return {supervisor.reason(), supervisor.stop_frame(), supervisor.last_valid_frame()};
}

}  // namespace wm::train
