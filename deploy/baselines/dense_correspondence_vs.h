#pragma once
// The image-space law of the ViT-VS-E2H baseline (paper §IV-B, SPEC §9; Scherl et al. 2025, "ViT-VS"):
// dense backbone descriptors of the current and the goal frame, mutual-nearest-neighbour correspondences
// between the two 32×32 grids, the patch centres as image points, their depth read from the registered
// depth image, and classic point IBVS v_c = −λ L⁺ (s − s*). The eye-to-hand mapping (camera velocity →
// target motion → joints) is the caller's.
//
// Eye-to-hand: the camera is fixed and the target moves. The law is the eye-in-hand one, so it only makes
// sense for points rigidly attached to the target. Static background correspondences have s = s* whatever
// the robot does, and each adds rows L_i v = 0 to the least squares. Where no twist can move the target
// and keep the background still (a turn about the optical axis, an approach), they vote against the
// motion and hold the command back (a textured wall holds an in-plane turn to ~0, see the tests); where
// parallax allows it (a lateral shift, wall behind the target), the twist gains a rotation about the
// camera centre that the target does not need. No mask or tag may be used, so they are removed by depth
// alone: pixels without geometry (depth 0 or non-finite: the simulator's background plate, a real
// sensor's invalid returns) carry no point, a depth window [min_depth, max_depth] set to the rig's
// working volume drops a wall or table behind it, and an optional goal depth image keeps goal cells off
// the background too. Arm links inside the volume move, but not rigidly with the target; the robust
// reweighting down-weights such disagreeing points.
#include <cstdint>
#include <memory>
#include <vector>

#include <Eigen/Core>
#include <opencv2/core.hpp>

#include "deploy/baselines/camera_velocity.h"
#include "deploy/baselines/point_ibvs.h"
#include "deploy/perception/descriptor_grid.h"
#include "deploy/perception/perception_config.h"
#include "deploy/types.h"
#include "nn/backbone/backbone.h"

namespace wm::deploy {

// The defaults reproduce ViT-VS: plain mutual nearest neighbours, patch centres as points, plain least
// squares. In the camera-only loop of tests/test_dense_vs.cpp (weight-free backbone, textured plane) that
// leaves ~20 mm and a growing rotation; subcell = true with Tukey reweighting converges to a few mm and
// ~2°.
struct DenseCorrespondenceVsOptions {
  double gain = 0.5;            // λ of v_c = −λ L⁺ (s − s*), 1/s
  double min_similarity = 0.5;  // cosine similarity a mutual nearest neighbour needs to be kept
  int max_correspondences = 0;  // the law uses at most this many, the most similar first (0 = all)
  int min_correspondences = 6;  // fewer surviving correspondences: no command (ok = false)
  // Refine each current point below a cell by a Gaussian peak through the goal descriptor's similarity
  // to the current cell's left/right and upper/lower neighbours. ViT-VS uses the patch centres as they
  // are; refining removes the half-cell quantization of s (10 px at 640×480) that limits precision.
  bool subcell = false;
  // Depth of a current point: median of the valid depth pixels in a cell-sized window centred on it.
  double min_depth = 0.05, max_depth = 4.0;  // m: the working volume; outside it a pixel is not valid
  double min_depth_coverage = 0.5;           // fraction of the window's pixels that must be valid
  // Iteratively reweighted least squares on the per-point residual r_i = ‖L_i u − e_i‖, the scale σ from
  // the residuals' median (0 iterations = plain least squares, as ViT-VS). Huber: w = min(1, k σ / r);
  // Tukey's biweight: w = (1 − (r / c σ)²)² below c σ, else 0, which drops gross mismatches entirely.
  int robust_iterations = 0;
  enum class RobustWeight { kHuber, kTukey } robust_weight = RobustWeight::kHuber;
  double huber_k = 1.345, tukey_c = 4.685;  // in robust standard deviations (95 % Gaussian efficiency)
};

// One correspondence the law used: goal cell ↔ current cell, their points in frame pixels.
struct DenseCorrespondence {
  int goal_cell = 0, current_cell = 0;  // grid index gy·32 + gx
  cv::Point2d goal_px, current_px;      // current_px refined below a cell when options.subcell
  float similarity = 0;                 // cosine
  double depth = 0;                     // Z of the current point, m
  double weight = 1;                    // final least-squares weight (1 without robust reweighting)
};

// How many correspondences survived each stage of the last step (for logging).
struct DenseCorrespondenceCounts {
  int mutual = 0;      // mutual nearest neighbours (goal cells with a depth, when a goal depth was given)
  int similar = 0;     // … at or above min_similarity
  int with_depth = 0;  // … with a valid depth at the current point
  int used = 0;        // … after the max_correspondences cut
};

// The point interaction matrix is the 4-point IBVS law's (deploy/baselines/point_ibvs.h).

class DenseCorrespondenceVs {
 public:
  // goal_rgb: CV_8UC3, RGB order, intrinsics.width × intrinsics.height; described once here.
  // goal_depth (optional, CV_32F metres, same size): when given, goal cells without a valid depth (the
  // background plate, a wall outside the working volume) are not matched either, so a target cell cannot
  // be paired with static background seen in the goal frame.
  DenseCorrespondenceVs(std::unique_ptr<nn::Backbone> backbone, const Intrinsics& intrinsics,
                        const cv::Mat& goal_rgb, const DenseCorrespondenceVsOptions& options = {},
                        const cv::Mat& goal_depth = cv::Mat());
  // The backbone from make_backbone (DINOv2 when cfg names it and its weights exist).
  DenseCorrespondenceVs(const BackboneConfig& backbone, const Intrinsics& intrinsics, const cv::Mat& goal_rgb,
                        const DenseCorrespondenceVsOptions& options = {},
                        const cv::Mat& goal_depth = cv::Mat());

  // current_rgb: CV_8UC3 RGB, current_depth: CV_32F metres (0 = no geometry), both the camera's size.
  // Throws std::invalid_argument naming the image and what is wrong with it.
  CameraVelocityStep step(const cv::Mat& current_rgb, const cv::Mat& current_depth);

  // The correspondences the last step's law used, and how many survived each stage.
  const std::vector<DenseCorrespondence>& correspondences() const { return used_; }
  const DenseCorrespondenceCounts& counts() const { return counts_; }

  const DescriptorGrid& goal_descriptors() const { return goal_; }
  const DenseCorrespondenceVsOptions& options() const { return opt_; }
  const Intrinsics& intrinsics() const { return k_; }
  const nn::Backbone& backbone() const { return *backbone_; }

 private:
  void match_mutual_nearest();  // current_ × goal_ → candidates_
  // Median of the valid depths in the cell-sized window around px; false when too few are valid.
  bool depth_at(const cv::Mat& depth, cv::Point2d px, double& z);
  void refine_subcell(DenseCorrespondence& c) const;
  // u = argmin Σ w_i ‖L_i u − e_i‖² over used_ (weights from used_[i].weight).
  Twist weighted_least_squares() const;

  std::unique_ptr<nn::Backbone> backbone_;
  Intrinsics k_;
  DenseCorrespondenceVsOptions opt_;
  DescriptorGrid goal_, current_;
  cv::Mat resize_scratch_;
  // Scratch kept between steps so a step allocates nothing once warm.
  std::vector<float> similarity_;                                 // (1024 current, 1024 goal) cosine
  std::vector<int> best_goal_of_current_, best_current_of_goal_;  // (1024)
  std::vector<float> column_best_;                                // (1024) best similarity per goal cell
  std::vector<uint8_t> goal_cell_has_depth_;                      // (1024), all 1 without a goal depth
  std::vector<float> depth_window_;                               // valid depths of one window
  std::vector<DenseCorrespondence> candidates_, used_;
  std::vector<double> residuals_, sorted_residuals_;
  DenseCorrespondenceCounts counts_;
};

}  // namespace wm::deploy
