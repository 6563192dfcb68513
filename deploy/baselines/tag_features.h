#pragma once
// The geometric baselines' OWN AprilTag measurement (ViSP's vpDetectorAprilTag + a square PnP).
//
// These baselines are allowed the tag geometry online, unlike WM-VS: the paper's Table I lists Moment-VS with
// online explicit features (the tag corners, and the plane 1/Z = Ax + By + C from the marker pose), and the
// 4-point IBVS textbook reference (SPEC §9) uses the same measurement. WM-VS servos from images alone. This
// detector is the baselines' own; deploy/tag_detector.h is the external evaluator's measuring tool (OpenCV
// aruco) and stays evaluation-only, so the two paths stay visibly separate.
#include <array>
#include <memory>
#include <optional>
#include <string>

#include <Eigen/Core>
#include <opencv2/core.hpp>

#include "deploy/types.h"

namespace wm::deploy {

// One tag measurement as the baselines consume it.
struct TagObservation {
  // Pixels (pixel centres at integer coordinates, the OpenCV convention), in the order TL, TR, BR, BL of
  // the marker bitmap as seen when the tag faces the camera upright: the same order and the same corner
  // identities as OpenCV aruco (deploy/tag_detector.h) reports.
  std::array<Eigen::Vector2d, 4> corners;
  // camera←tag. Tag frame: origin at the tag centre, x right, y up (toward the bitmap's top), z out of the
  // printed face (toward a camera that sees it), the evaluator's convention.
  Pose camera_T_tag = Pose::Identity();
};

// The four corners of a tag of side `tag_size` (m) in its own frame (see TagObservation), same order.
std::array<Eigen::Vector3d, 4> tag_corners_in_tag_frame(double tag_size);

// camera←tag from four corner pixels (TagObservation order) by PnP for a planar square
// (cv::SOLVEPNP_IPPE_SQUARE). nullopt when PnP fails or gives a non-finite pose.
std::optional<Pose> tag_pose_from_corners(const std::array<Eigen::Vector2d, 4>& corners,
                                          const Intrinsics& intrinsics, double tag_size);

// The tag plane as inverse depth over normalized image coordinates, 1/Z = A x + B y + C (x = X/Z, y = Y/Z
// in the camera frame): the form ViSP's moment features and the point interaction matrix take. Returns
// (A, B, C) in 1/m. Throws std::invalid_argument when the plane passes through the camera centre (seen
// edge-on) or the pose is not finite.
Eigen::Vector3d tag_plane_inverse_depth(const Pose& camera_T_tag);

// What makes `obs` unusable for an image-based law, or "" when nothing does: non-finite corners or pose, a
// polygon that is not strictly convex in the TL, TR, BR, BL order with a positive area (degenerate,
// self-intersecting, mirrored or seen from the back), a tag not in front of the camera.
std::string tag_observation_problem(const TagObservation& obs);

class BaselineTagDetector {
 public:
  // `tag_size`: side of the black-bordered tag in metres (SPEC §3: AprilTag 36h11, ID 0, 0.066125 m).
  explicit BaselineTagDetector(const Intrinsics& intrinsics, double tag_size = 0.066125, int tag_id = 0);
  ~BaselineTagDetector();
  BaselineTagDetector(BaselineTagDetector&&) noexcept;
  BaselineTagDetector& operator=(BaselineTagDetector&&) noexcept;

  // `image`: CV_8UC3 in RGB order, or CV_8UC1 grey. nullopt when tag `tag_id` is not found (or its PnP
  // fails). Non-const: ViSP's detector keeps per-call state.
  std::optional<TagObservation> detect(const cv::Mat& image);

  double tag_size() const { return tag_size_; }
  int tag_id() const { return tag_id_; }

 private:
  struct Impl;  // keeps ViSP out of this header
  std::unique_ptr<Impl> impl_;
  Intrinsics intrinsics_;
  double tag_size_;
  int tag_id_;
};

}  // namespace wm::deploy
