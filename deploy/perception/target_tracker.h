#pragma once
// Causal target tracking against the goal image (paper §III-A, SPEC §5). The goal's target region comes
// from a segmenter once; the initial image is associated to it by descriptor matching over the full frame;
// each later frame is matched first inside a margin around the last reliable region, then over the full
// frame when that fails. The current region is the goal mask carried over by the estimated motion, so it
// keeps the goal's outline instead of drifting. When no estimate is reliable the mask falls back to the
// full frame (what the adapter is trained to expect for an unreliable mask) and the servo coordinate is
// marked invalid.
#include <vector>

#include <opencv2/core.hpp>

#include "deploy/perception/descriptor_grid.h"
#include "deploy/perception/servo_coordinate.h"
#include "deploy/types.h"

namespace wm::deploy {

struct TrackerOptions {
  MatchOptions match;  // full-frame association and frame-to-frame matching
  MatchOptions aligned_match{0.6, 0.03, 1, true,
                             2.0};  // goal vs the current frame warped into the goal's frame
  // Final estimate: goal vs the current frame itself, gated around the aligned prediction. Unlike the
  // warped pass it has no interpolation bias at zero error.
  MatchOptions direct_match{0.6, 0.03, 1, true, 1.5};
  SimilarityOptions similarity;
  double region_coverage = 0.5;  // a cell is in the goal region when the goal mask covers this fraction
  int search_margin = 3;         // cells around the last region searched for frame-to-frame matches
  int refine_passes = 1;         // warp → match → correct iterations per frame
  // Association views: the goal image re-rendered under in-plane rotations (deg) × scales about its
  // target, and under tilts (foreshortening by `association_tilt` along 4 directions) at scale 1, so that
  // one of them looks like the current frame up to a small similarity even when the target is seen from
  // a very different angle (in the spirit of ASIFT). Built once per goal; an association matches the
  // current frame against every view.
  std::vector<double> association_rotations{-40.0, 0.0, 40.0};
  std::vector<double> association_scales{0.75, 1.0, 1.33};
  double association_tilt = 0.6;  // 1 = no tilted views
  // Carry the mask over with a homography fitted to the aligned inliers when there are this many
  // (a plane seen in perspective); below it, or when the fit is degenerate, with the similarity.
  int homography_min_inliers = 16;
  // Photometric refinement (ECC, Evangelidis & Psarakis 2008) of the goal → current homography inside
  // the goal mask, at quarter then half resolution, started from the descriptor estimate. Descriptor matches
  // on a 32×32 grid locate the target to a fraction of a cell; the refinement brings that to a fraction of a
  // pixel. A refinement that does not converge or ends far from its start is discarded.
  // Temporal consistency: a frame whose estimate turns the target by more than this from the last
  // reliable frame (deg) is not reliable. 5 Hz frames of an arm cannot spin the target that fast; a
  // symmetric target (a rectangular board) can produce such a flipped match.
  double max_step_rotation_deg = 30.0;
  int max_failures = 3;
  // A causal estimate with fewer inliers than this is challenged by a full association, which replaces it
  // when it has `switch_ratio` times the inliers (0 = never challenge).
  int verify_below_inliers = 40;
  double switch_ratio = 1.5;  // consecutive unreliable frames after which the last estimate is forgotten
  bool photometric_refine = true;
  // The refinement's motion model. Affine (6 DoF) by default: a homography's two perspective terms are
  // barely constrained on a mostly plain target and let ECC wander off.
  bool refine_homography = false;
  int refine_iterations = 15;
  double refine_min_correlation = 0.6;
  double refine_max_shift_cells = 3.0;  // largest move of the goal region's corners the refinement may make
};

struct TrackResult {
  bool reliable = false;            // the goal-aligned estimate passed every check: e is valid (m = 1)
  bool full_frame_fallback = true;  // mask is the whole frame
  bool reassociated = false;        // the causal prediction failed and a full association ran
  SimilarityEstimate similarity;    // of the last aligned pass (inliers, matches)
  cv::Matx33d goal_to_current_similarity = cv::Matx33d::eye();
  ServoVector e{0, 0, 0, 0};                         // current minus goal; zero when not reliable
  cv::Matx33d goal_to_current = cv::Matx33d::eye();  // what carried the goal mask over
  cv::Mat mask;                                      // CV_8U, frame size, 255 on the target
  std::vector<float> grid_mask;                      // (32,32) coverage of `mask`
};

class TargetTracker {
 public:
  TargetTracker(nn::Backbone& backbone, const Intrinsics& intrinsics, TrackerOptions options = {});

  // goal_mask: CV_8U, the goal frame's size, non-zero on the target (from a TargetSegmenter).
  void set_goal(const cv::Mat& goal_rgb, const cv::Mat& goal_mask);
  // Full-frame association (the initial image); resets the causal state.
  const TrackResult& associate(const cv::Mat& rgb);
  // The next frame in time: predicted from the previous frame by frame-to-frame matching, then aligned
  // to the goal; a full association when that fails.
  const TrackResult& track(const cv::Mat& rgb);

  const DescriptorGrid& goal_descriptors() const { return goal_; }
  const std::vector<float>& goal_grid_mask() const { return goal_coverage_; }
  // The current frame's own grid (what the adapter sees), valid after associate()/track().
  const DescriptorGrid& current_descriptors() const { return current_; }
  const TrackResult& last() const { return result_; }
  cv::Point2d goal_reference() const { return goal_reference_; }

 private:
  // Goal-aligned refinement from a predicted goal→current similarity; true when reliable.
  bool align(const cv::Mat& rgb, cv::Matx33d predicted, int passes, const MatchOptions& first_pass);
  // Gated goal → current matching around `predicted`; replaces result_'s estimate when it is reliable
  // with at least `min_inliers` inliers.
  bool direct(const cv::Matx33d& predicted, int min_inliers);
  bool full_association(const cv::Mat& rgb);
  void build_goal_views(const cv::Mat& goal_rgb);
  void finish(bool reliable);
  // ECC refinement of result_.goal_to_current; updates it (and the similarity) when it converges.
  void photometric_refine(const cv::Mat& rgb);

  nn::Backbone& backbone_;
  Intrinsics intrinsics_;
  TrackerOptions opt_;
  DescriptorGrid goal_, current_, previous_, warped_;
  cv::Mat goal_mask_, scratch_, warped_rgb_;
  cv::Mat goal_gray_, goal_refine_mask_, current_gray_;  // half resolution, for the refinement
  cv::Mat goal_gray_coarse_, goal_refine_mask_coarse_, current_gray_coarse_;  // quarter resolution
  cv::Mat input_mask_;
  std::vector<cv::Point2d> goal_region_points_;  // goal mask samples for the similarity fit
  std::vector<float> goal_coverage_;
  std::vector<uint8_t> goal_region_, last_region_;
  const std::vector<uint8_t> all_cells_ = std::vector<uint8_t>(size_t(kCells), 1);  // full-frame search
  std::vector<Match> aligned_matches_;
  struct GoalView {
    cv::Matx33d goal_to_view;
    DescriptorGrid grid;
    std::vector<uint8_t> region;
  };
  std::vector<GoalView> goal_views_;
  cv::Matx33d last_similarity_ = cv::Matx33d::eye();
  cv::Point2d goal_reference_;
  bool has_goal_ = false, has_last_ = false;
  int failures_ = 0;  // consecutive unreliable frames; the causal state is dropped after a few
  TrackResult result_;
};

}  // namespace wm::deploy
