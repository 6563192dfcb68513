#include "train/trial_evaluator.h"

namespace wm::train {

TrialEvaluator::TrialEvaluator(const deploy::Intrinsics& intrinsics, double tag_size,
                               std::optional<TagCorners> goal_corners,
                               const deploy::RM75Kinematics& kinematics, const deploy::JointVector& goal_q,
                               StopSupervisorConfig supervisor)
    : intrinsics_(intrinsics),
      tag_size_(tag_size),
      detector_(intrinsics, tag_size),
      goal_(goal_corners),
      kin_(&kinematics),
      goal_q_(goal_q),
      supervisor_(supervisor) {}

std::optional<TagCorners> TrialEvaluator::detect(const cv::Mat& rgb) const {
  const auto d = detector_.detect(rgb);
  if (!d) return std::nullopt;
  return d->corners;
}

bool TrialEvaluator::observe(const cv::Mat& rgb, const deploy::JointVector& true_q) {
  EvaluatedFrame f;
  f.tcp = tcp_error(*kin_, true_q, goal_q_);  // ground truth: evaluation only
  if (!goal_) {
    frames_.push_back(f);
    return true;
  }
  std::optional<deploy::TagDetection> d = detector_.detect(rgb);
  if (hook_) hook_(d);
  if (d) {
    f.corners = d->corners;
    f.corner_rmse_px = corner_rmse_px(d->corners, *goal_);
    f.tag_error = normalized_tag_error(d->corners, *goal_, intrinsics_);
    try {
      const PoseError pe = tag_pose_error(d->corners, *goal_, intrinsics_, tag_size_);
      f.translation_mm = pe.translation_mm, f.rotation_deg = pe.rotation_deg;
    } catch (const std::runtime_error&) {
      // PnP without a pose: treat the frame as one without a usable detection, like a missed tag.
      const TcpError tcp = f.tcp;
      f = EvaluatedFrame{};
      f.tcp = tcp;
    }
  }
  frames_.push_back(f);
  const bool stop = supervisor_.update(f.corners ? std::optional<double>(f.tag_error) : std::nullopt);
  return !stop;
}

}  // namespace wm::train
