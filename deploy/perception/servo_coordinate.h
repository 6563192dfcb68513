#pragma once
// The directional servo coordinate e = [Δx, Δy, Δlog s, Δθ] (paper §III-B, SPEC §5) from descriptor grids:
// mutual-nearest-neighbour matches between the goal's and the current frame's target cells, rejection of
// low-similarity and ambiguous matches, and a RANSAC similarity transform goal → current.
#include <array>
#include <vector>

#include <opencv2/core.hpp>

#include "deploy/perception/descriptor_grid.h"
#include "deploy/types.h"

namespace wm::deploy {

struct MatchOptions {
  double min_similarity = 0.75;  // cosine similarity of a kept match
  // Ambiguity: the best similarity must beat the best outside the match's neighbourhood by this margin
  // (cells next to the best one are alike by construction, so they are not rivals).
  double min_margin = 0.03;
  int neighbourhood = 1;  // cells around the best match excluded from the rival search
  bool subcell = true;    // refine the current-frame location by a parabola through neighbour similarities
  // Gating: when ≥ 0, a goal cell may only match current cells at most this many cells away in x and y
  // from where the predicted motion puts it.
  double max_offset_cells = -1;
};

struct Match {
  int goal_cell = 0, current_cell = 0;
  cv::Point2d goal_px, current_px;  // frame pixels; current_px refined below a cell when subcell
  float similarity = 0;
};

// `goal_region` / `current_region`: (32,32) flags of the cells to match (non-zero = inside).
// `predicted` (goal px → current px) centres the gating window.
std::vector<Match> mutual_matches(const DescriptorGrid& goal, const std::vector<uint8_t>& goal_region,
                                  const DescriptorGrid& current, const std::vector<uint8_t>& current_region,
                                  const MatchOptions& options,
                                  const cv::Matx33d& predicted = cv::Matx33d::eye());

struct SimilarityOptions {
  double ransac_threshold_cells = 0.75;  // reprojection threshold in cell widths
  int min_inliers = 8;
  double min_inlier_ratio = 0.3;
  double max_abs_log_scale = 1.2;  // |log s| beyond this is a failure, not a motion
  int max_iterations = 2000;
};

struct SimilarityEstimate {
  bool valid = false;
  cv::Matx23d goal_to_current = cv::Matx23d(1, 0, 0, 0, 1, 0);  // [sR | t], frame pixels
  int matches = 0, inliers = 0;
  std::vector<uint8_t> inlier_flags;  // per match
};

// RANSAC (OpenCV's 4-DoF estimateAffinePartial2D, fixed internal seed, so deterministic) and a
// least-squares refit on the inliers.
SimilarityEstimate estimate_similarity(const std::vector<Match>& matches, double cell_px,
                                       const SimilarityOptions& options);

// e = [Δx, Δy, Δlog s, Δθ]: where the similarity moves the goal target's reference point (the goal
// region's centroid), current minus goal, in normalized image coordinates ((u − cx)/fx, (v − cy)/fy);
// log of the scale ratio; in-plane rotation wrapped to (−π, π].
using ServoVector = std::array<double, 4>;
ServoVector servo_vector(const cv::Matx23d& goal_to_current, cv::Point2d goal_reference_px,
                         const Intrinsics& k);

// The similarity that best maps 4+ goal points onto current points (least squares; used by the evaluator
// on tag corners, and for the inlier refit).
cv::Matx23d fit_similarity(const std::vector<cv::Point2d>& from, const std::vector<cv::Point2d>& to);

// d(e) = sqrt(mean((e/σ)²)).
double servo_distance(const ServoVector& e, const ServoVector& sigma);

}  // namespace wm::deploy
