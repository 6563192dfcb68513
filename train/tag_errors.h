#pragma once
// The external evaluator's per-frame errors from AprilTag corners (SPEC §8, paper §IV-A, eqs. corner and
// tag_norm). These are measurements of a servoing run, never inputs: the controller never sees them.
// Corners are undistorted pixels in OpenCV aruco order (TL, TR, BR, BL of the tag in its own frame), the
// order deploy::TagDetector returns; current and goal must use the same order.
#include <array>

#include <opencv2/core.hpp>

#include "deploy/types.h"

namespace wm::train {

using TagCorners = std::array<cv::Point2d, 4>;  // [4] (u, v) in px

// E_corner = sqrt(mean_i ‖c_i − c*_i‖²), px.
double corner_rmse_px(const TagCorners& current, const TagCorners& goal);

// E_tag = sqrt(Σ_i ‖c̄_i − c̄*_i‖²) with c̄ = ((u − cx)/fx, (v − cy)/fy): dimensionless, a sum (not a mean)
// over the 4 corners as the paper writes it, so E_tag ≈ 2·E_corner/f for fx ≈ fy = f.
double normalized_tag_error(const TagCorners& current, const TagCorners& goal,
                            const deploy::Intrinsics& intrinsics);

struct PoseError {
  double translation_mm = 0;  // ‖t_cur − t_goal‖
  double rotation_deg = 0;    // geodesic angle of R_cur·R_goalᵀ, in [0, 180]
};

// Pose error between two camera←tag poses (translations in metres, as deploy::Pose is everywhere). The
// same formula serves the TCP errors of the zero-shot study (paper eq. zero_shot_pose: the angle of
// R_goalᵀ·R_cur equals that of R_cur·R_goalᵀ).
PoseError pose_error(const deploy::Pose& current, const deploy::Pose& goal);

// camera←tag from the 4 corners with cv::solvePnP(SOLVEPNP_IPPE_SQUARE) refined by cv::solvePnPRefineLM, no
// lens distortion, tag frame as deploy::TagDetector's (x right, y up, z out of the tag). `tag_side_m`: side
// of the black border, metres. A planar square keeps PnP's two-fold ambiguity when the tag is small or far;
// IPPE's lower-reprojection-error solution is the one kept.
// Throws std::invalid_argument for a non-positive side, std::runtime_error when PnP finds no pose.
deploy::Pose tag_pose_from_corners(const TagCorners& corners, const deploy::Intrinsics& intrinsics,
                                   double tag_side_m);

// The tag's pose error (paper §IV-A "for additional reporting"): PnP on both frames, then pose_error.
PoseError tag_pose_error(const TagCorners& current, const TagCorners& goal,
                         const deploy::Intrinsics& intrinsics, double tag_side_m = 0.066125);

}  // namespace wm::train
