#pragma once
// Moment-VS, the image-moment visual servoing baseline of the paper §IV-B (SPEC §9; Chaumette 2004, Tahri &
// Chaumette 2005), with ViSP 3.5: the tag's corner polygon (normalized image coordinates) is a dense polygon
// (vpMomentObject::DENSE_POLYGON, order 6); the six features are the normalized centroid (xn, yn), the
// normalized area an, two moment invariants for the out-of-plane rotations and the orientation α
// (vpMomentCommon / vpFeatureMomentCommon); desired features come from the goal's corners and the goal's
// depth; the interaction matrices use the tag plane 1/Z = Ax + By + C from the CURRENT frame's tag PnP,
// recomputed every step; the law is vpServo's EYEINHAND_CAMERA, interaction matrix CURRENT, pseudo-inverse,
// v_c = −λ L⁺ (s − s*), λ = 0.4.
//
// Invariants: the tag is a square, i.e. centrally symmetric, so its odd centred moments vanish up to the
// perspective distortion; ViSP documents S_x, S_y as the choice for symmetric objects and the paper writes
// (x_g, y_g, a_n, s_x, s_y, α). In the kinematic runs of tests/test_geometric_vs.cpp from ten 30° / 19 cm
// starts, S_x, S_y reached the goal from 5, P_x, P_y (whose interaction rows vanish at a symmetric shape)
// from 1, settling ~45° off otherwise. Both are selectable; S_x, S_y is the default.
//
// Inherent limits (properties of the method on this target, not of the implementation): a square seen
// fronto-parallel has isotropic second-order moments, so α and S_x, S_y are undefined there (the
// constructor rejects such a goal, and step() reports !ok when a trajectory crosses it); and quarter turns of
// the square about its normal give the same region, hence the same features, so large rotations can settle
// in a false equilibrium a quarter turn off (3 of the 10 starts above).
//
// ViSP 3.5 quirk kept as is: its dense-polygon ∂xn/∂vx carries −A·xn where the derivative has −A·xn/2 (a
// small error in L only for a tilted plane; tests pin it down).
#include <memory>
#include <optional>
#include <string>

#include <Eigen/Core>

#include "deploy/baselines/camera_velocity.h"
#include "deploy/baselines/tag_features.h"
#include "deploy/types.h"

namespace wm::deploy {

enum class MomentInvariants {
  kSxSy,  // vpFeatureMomentCInvariant::selectSx() | selectSy(): for symmetric objects (default)
  kPxPy,  // vpFeatureMomentCInvariant::selectPx() | selectPy()
};

using MomentFeatureVector = Eigen::Matrix<double, 6, 1>;  // (xn, yn, an, i1, i2, α); xn, yn, an in m, α rad
using MomentInteraction = Eigen::Matrix<double, 6, 6>;    // ṡ = L v_c, v_c = (v, ω) of the camera

class MomentVs {
 public:
  struct Features {
    MomentFeatureVector s;
    MomentInteraction L;
  };

  // `goal`: the tag at the goal configuration (its corners give s*, the depth of its centre Z* scales an).
  // `lambda` > 0: the gain in 1/s. Throws std::invalid_argument when the goal observation is unusable or
  // its moment features are undefined (e.g. a fronto-parallel square).
  MomentVs(const Intrinsics& intrinsics, const TagObservation& goal, double lambda = 0.4,
           MomentInvariants invariants = MomentInvariants::kSxSy);
  ~MomentVs();
  MomentVs(MomentVs&&) noexcept;
  MomentVs& operator=(MomentVs&&) noexcept;

  // One control step from the current tag observation (corners → moments, camera_T_tag → plane A, B, C).
  // !ok, with the reason, for an unusable observation or when ViSP cannot compute the features. Non-const:
  // the ViSP task and moment databases are updated in place.
  CameraVelocityStep step(const TagObservation& current);

  // The features s and their interaction matrix for an observation (same references a*, μ3*, α*, Z* as the
  // law), from a fresh ViSP moment database. Throws std::invalid_argument when they cannot be computed.
  Features features(const TagObservation& obs) const;
  const MomentFeatureVector& goal_features() const { return goal_s_; }
  double lambda() const { return lambda_; }

 private:
  struct Impl;  // ViSP's moment databases and vpServo task (non-copyable, address-stable)
  std::unique_ptr<Impl> impl_;
  Intrinsics intrinsics_;
  double lambda_;
  MomentInvariants invariants_;
  MomentFeatureVector goal_s_;
};

}  // namespace wm::deploy
