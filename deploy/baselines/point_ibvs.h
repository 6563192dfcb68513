#pragma once
// Classic 4-point image-based visual servoing on the tag corners, the textbook reference baseline
// (SPEC §9; Chaumette & Hutchinson 2006): features s = the four corners in normalized image coordinates,
// the point interaction matrix with each corner's current depth from the tag plane (the tag geometry
// Table I allows the geometric baselines), and v_c = −λ L⁺ (s − s*).
#include <Eigen/Core>

#include "deploy/baselines/camera_velocity.h"
#include "deploy/baselines/tag_features.h"
#include "deploy/types.h"

namespace wm::deploy {

using PointFeatures = Eigen::Matrix<double, 8, 1>;        // (x1, y1, …, x4, y4), TagObservation order
using PointInteraction = Eigen::Matrix<double, 8, 6>;     // ṡ = L v_c, v_c = (v, ω) of the camera
using PointInteractionRow = Eigen::Matrix<double, 2, 6>;  // one point's (ẋ, ẏ) rows

// The interaction matrix of an image point at normalized coordinates (x, y) and depth Z (m) > 0 under a
// camera twist (v, ω) in the camera frame, for a static scene point (Ẋ = −v − ω × X):
//   ẋ = −vx/Z + x vz/Z + x y ωx − (1 + x²) ωy + y ωz,  ẏ = −vy/Z + y vz/Z + (1 + y²) ωx − x y ωy − x ωz.
PointInteractionRow point_interaction_matrix(double x, double y, double Z);

// The Moore–Penrose pseudo-inverse of a k×6 interaction matrix: ViSP's vpMatrix::pseudoInverse (SVD,
// singular values below 1e-6 × the largest count as zero). Instantiated for k = 6 and 8.
template <int Rows>
Eigen::Matrix<double, 6, Rows> pseudo_inverse(const Eigen::Matrix<double, Rows, 6>& m);

class PointIbvs {
 public:
  struct Features {
    PointFeatures s;
    PointInteraction L;
  };

  // `goal`: the tag at the goal configuration (its corners give s*). `lambda` > 0: the gain in 1/s.
  // Throws std::invalid_argument when the goal observation is unusable (see tag_observation_problem).
  PointIbvs(const Intrinsics& intrinsics, const TagObservation& goal, double lambda = 0.4);

  // One control step from the current tag observation: v_c = −λ L⁺ (s − s*) with L at the current corners
  // and the current depths (the tag plane of current.camera_T_tag at each corner's ray). !ok, with the
  // reason, for an unusable observation.
  CameraVelocityStep step(const TagObservation& current) const;

  // s and L for an observation (throws std::invalid_argument when it is unusable).
  Features features(const TagObservation& obs) const;
  const PointFeatures& goal_features() const { return goal_s_; }
  double lambda() const { return lambda_; }

 private:
  Intrinsics intrinsics_;
  double lambda_;
  PointFeatures goal_s_;
};

}  // namespace wm::deploy
