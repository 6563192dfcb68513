#pragma once
// The external evaluator of one closed-loop trial (SPEC §8, paper §IV-A). It watches the frames the
// controller was given and measures them with the AprilTag detector only: E_corner against the goal image's
// detected corners, E_tag, and the tag's PnP translation and rotation error; it feeds the shared stopping
// supervisor. Nothing flows back to the controller except "stop" (the ServoLoop observer's return value):
// it holds no reference to the controller, perception or model, and they hold none to it.
//
// Separately, and for evaluation only, it records the TCP pose error from forward kinematics of the
// simulator's true joints against the goal joints (the zero-shot and background studies' E_trans / E_rot,
// and the only error the 3D targets without a tag have). That ground truth stays here.
#include <functional>
#include <limits>
#include <optional>
#include <vector>

#include <opencv2/core.hpp>

#include "deploy/rm75_kinematics.h"
#include "deploy/tag_detector.h"
#include "train/stop_supervisor.h"
#include "train/tag_errors.h"
#include "train/trial_sampler.h"

namespace wm::train {

struct EvaluatedFrame {
  std::optional<TagCorners> corners;                                 // detected on this frame
  double corner_rmse_px = std::numeric_limits<double>::quiet_NaN();  // NaN without corners
  double tag_error = std::numeric_limits<double>::quiet_NaN();
  double translation_mm = std::numeric_limits<double>::quiet_NaN();  // tag PnP
  double rotation_deg = std::numeric_limits<double>::quiet_NaN();
  TcpError tcp;  // forward kinematics (ground truth)
};

class TrialEvaluator {
 public:
  // Lets a test alter what the detector reported (e.g. shift the corners) before anything is computed.
  using DetectionHook = std::function<void(std::optional<deploy::TagDetection>&)>;

  // Tag mode: goal_corners are the goal image's detected corners. Without them (a 3D target with no tag)
  // only the TCP error is recorded and the supervisor is not consulted: the trial's max duration ends it.
  TrialEvaluator(const deploy::Intrinsics& intrinsics, double tag_size,
                 std::optional<TagCorners> goal_corners, const deploy::RM75Kinematics& kinematics,
                 const deploy::JointVector& goal_q, StopSupervisorConfig supervisor = {});
  void set_detection_hook(DetectionHook hook) { hook_ = std::move(hook); }

  // The goal image's corners as this evaluator measures them (the detector on the goal image).
  std::optional<TagCorners> detect(const cv::Mat& rgb) const;

  // Measures one control cycle's frame (RGB, what the controller saw) and the simulator's true joints at
  // that frame; returns false when the trial must stop.
  bool observe(const cv::Mat& rgb, const deploy::JointVector& true_q);

  bool tag_mode() const { return goal_.has_value(); }
  const std::optional<TagCorners>& goal_corners() const { return goal_; }
  const std::vector<EvaluatedFrame>& frames() const { return frames_; }
  const StopSupervisor& supervisor() const { return supervisor_; }

 private:
  deploy::Intrinsics intrinsics_;
  double tag_size_;
  deploy::TagDetector detector_;
  std::optional<TagCorners> goal_;
  const deploy::RM75Kinematics* kin_;  // the rig's; outlives the evaluator
  deploy::JointVector goal_q_;
  StopSupervisor supervisor_;
  DetectionHook hook_;
  std::vector<EvaluatedFrame> frames_;
};

}  // namespace wm::train
