#pragma once
// The stopping supervisor every method shares (SPEC §8, paper §IV-A): a trial ends when E_tag has not
// decreased for `stall_updates` consecutive closed-loop updates, or the tag's corners are missing for
// `missing_frames` consecutive frames; the last valid frame is then the trial's final frame. It belongs to
// the external evaluator: the controller never sees E_tag or the supervisor's state.
//
// Interpretation of the wording (the paper leaves these open):
//  - one update() call is one closed-loop controller update, which is one camera frame (5 Hz), so "updates"
//    and "frames" count the same calls;
//  - "E_tag has not decreased" = no new minimum: an update counts as a decrease only when its E_tag is
//    strictly below the best E_tag seen so far in the trial. A drop relative to the previous frame that
//    stays above the best, or a tie with the best, is not a decrease. The first valid frame sets the best;
//  - an update without corners has no E_tag, so it cannot decrease it: it counts toward the stall run as
//    well as toward the missing run (otherwise a trial flickering between lost and stalled frames never
//    ends). A missing frame before any valid frame counts toward both the same way;
//  - when both rules fire on the same update, the reason is kCornersMissing (the more specific cause);
//  - the frame that triggers a stop is the stop frame; the trial's final frame for the metrics is
//    last_valid_frame(), the last frame with corners (the stop frame itself when the stall rule fires on a
//    frame with corners).
#include <cstdint>
#include <optional>
#include <span>
#include <string_view>

namespace wm::train {

struct StopSupervisorConfig {
  int stall_updates = 50;   // consecutive updates without a new E_tag minimum
  int missing_frames = 30;  // consecutive frames without tag corners
};

enum class StopReason { kRunning, kTagErrorStalled, kCornersMissing };
std::string_view stop_reason_name(StopReason reason);  // "running", "tag_error_stalled", "corners_missing"

class StopSupervisor {
 public:
  // Throws std::invalid_argument unless both thresholds are ≥ 1.
  explicit StopSupervisor(StopSupervisorConfig config = {});

  // Feeds frame number updates(): its E_tag (≥ 0, finite), or nullopt when the corners were not detected.
  // Returns true when the trial must stop at this frame. Throws std::logic_error once stopped (feeding a
  // finished trial is a caller bug) and std::invalid_argument for a negative or non-finite E_tag.
  bool update(std::optional<double> tag_error);

  bool stopped() const { return reason_ != StopReason::kRunning; }
  StopReason reason() const { return reason_; }
  int64_t updates() const { return updates_; }  // frames fed so far
  std::optional<int64_t> stop_frame() const;    // index of the frame that stopped it
  std::optional<int64_t> last_valid_frame() const { return last_valid_frame_; }  // last frame with corners
  std::optional<double> best_tag_error() const { return best_tag_error_; }
  int updates_since_best() const { return stall_run_; }
  int consecutive_missing() const { return missing_run_; }

 private:
  StopSupervisorConfig config_;
  StopReason reason_ = StopReason::kRunning;
  int64_t updates_ = 0;
  std::optional<int64_t> last_valid_frame_;
  std::optional<double> best_tag_error_;
  int stall_run_ = 0;
  int missing_run_ = 0;
};

struct StopReplay {
  StopReason reason = StopReason::kRunning;  // kRunning: the sequence ended before any rule fired
  std::optional<int64_t> stop_frame;
  std::optional<int64_t> last_valid_frame;
};

// Replays a recorded E_tag sequence ([T], NaN = corners missing) through a fresh supervisor, stopping at the
// first frame a rule fires; for offline re-scoring of logged trials.
StopReplay replay_stop_supervisor(std::span<const double> tag_error, StopSupervisorConfig config = {});

}  // namespace wm::train
