#include "deploy/baselines/moment_vs.h"

#include <cmath>
#include <exception>
#include <stdexcept>
#include <vector>

#include <visp3/core/vpColVector.h>
#include <visp3/core/vpMatrix.h>
#include <visp3/core/vpMomentCommon.h>
#include <visp3/core/vpMomentObject.h>
#include <visp3/core/vpPoint.h>
#include <visp3/visual_features/vpFeatureMomentCommon.h>
#include <visp3/vs/vpServo.h>

namespace wm::deploy {

namespace {

// Moments up to order 6: vpFeatureMomentCInvariant's interaction matrix needs the order-5 invariants'
// derivatives (ViSP: "use vpMomentObject(6)" for moment-based visual servoing).
constexpr unsigned kMomentOrder = 6;

unsigned invariant_selection(MomentInvariants invariants) {
  return invariants == MomentInvariants::kSxSy
             ? vpFeatureMomentCInvariant::selectSx() | vpFeatureMomentCInvariant::selectSy()
             : vpFeatureMomentCInvariant::selectPx() | vpFeatureMomentCInvariant::selectPy();
}

// The corner polygon in normalized image coordinates, TL, TR, BR, BL: with image y down this is the
// vertex order ViSP's DENSE_POLYGON integrates to a positive area (its vpFeatureMomentArea asserts a > 0).
std::vector<vpPoint> normalized_polygon(const TagObservation& obs, const Intrinsics& intrinsics) {
  std::vector<vpPoint> polygon(4);
  for (int k = 0; k < 4; ++k) {
    polygon[k].set_x((obs.corners[k].x() - intrinsics.cx) / intrinsics.fx);
    polygon[k].set_y((obs.corners[k].y() - intrinsics.cy) / intrinsics.fy);
  }
  return polygon;
}

// The goal references every moment database is built with: the desired area a* and depth Z* (for
// an = Z* √(a*/a)), and the desired third-order centred moments μ3* and orientation α* (vpMomentAlpha uses
// them to resolve α beyond ±π/2).
struct GoalReference {
  double area = 0;
  std::vector<double> mu3;
  double alpha = 0;
  double depth = 0;
};

// One observation's moments (vpMomentCommon) and moment features (vpFeatureMomentCommon), which refer to
// the moments by address: hence heap-allocated and never moved.
struct MomentDatabase {
  vpMomentObject polygon{kMomentOrder};
  vpMomentCommon moments;
  vpFeatureMomentCommon features;

  explicit MomentDatabase(const GoalReference& goal)
      : moments(goal.area, goal.mu3, goal.alpha, goal.depth), features(moments) {
    polygon.setType(vpMomentObject::DENSE_POLYGON);
  }

  void update(const TagObservation& obs, const Intrinsics& intrinsics) {
    std::vector<vpPoint> vertices = normalized_polygon(obs, intrinsics);
    const Eigen::Vector3d plane = tag_plane_inverse_depth(obs.camera_T_tag);  // (A, B, C)
    polygon.fromVector(vertices);
    moments.updateAll(polygon);
    features.updateAll(plane.x(), plane.y(), plane.z());
  }

  MomentVs::Features read(unsigned selection) {
    MomentVs::Features f;
    const vpColVector centroid = features.getFeatureGravityNormalized().get_s();
    const vpColVector invariants = features.getFeatureCInvariant().get_s(selection);
    f.s << centroid[0], centroid[1], features.getFeatureAn().get_s()[0], invariants[0], invariants[1],
        features.getFeatureAlpha().get_s()[0];
    vpMatrix L = features.getFeatureGravityNormalized().interaction();
    L.stack(features.getFeatureAn().interaction());
    L.stack(features.getFeatureCInvariant().interaction(selection));
    L.stack(features.getFeatureAlpha().interaction());
    for (int r = 0; r < 6; ++r)
      for (int c = 0; c < 6; ++c) f.L(r, c) = L[r][c];
    return f;
  }
};

// Computes the features of `obs` with `db`, turning ViSP's exceptions and undefined values into
// std::invalid_argument with context.
MomentVs::Features compute_features(MomentDatabase& db, const TagObservation& obs,
                                    const Intrinsics& intrinsics, unsigned selection, const char* who) {
  if (const std::string problem = tag_observation_problem(obs); !problem.empty())
    throw std::invalid_argument(std::string(who) + ": " + problem);
  MomentVs::Features f;
  try {
    db.update(obs, intrinsics);
    f = db.read(selection);
  } catch (const std::invalid_argument&) {
    throw;
  } catch (const std::exception& e) {
    throw std::invalid_argument(std::string(who) +
                                ": ViSP could not compute the moment features: " + e.what());
  }
  if (!f.s.allFinite() || !f.L.allFinite())
    throw std::invalid_argument(std::string(who) +
                                ": moment features or interaction matrix not finite (a tag polygon with "
                                "isotropic second-order moments, e.g. a square seen fronto-parallel, has no "
                                "defined orientation α nor invariants)");
  return f;
}

}  // namespace

struct MomentVs::Impl {
  GoalReference reference;
  std::unique_ptr<MomentDatabase> goal, current;
  vpServo task;
};

MomentVs::MomentVs(const Intrinsics& intrinsics, const TagObservation& goal, double lambda,
                   MomentInvariants invariants)
    : impl_(std::make_unique<Impl>()), intrinsics_(intrinsics), lambda_(lambda), invariants_(invariants) {
  if (!(lambda > 0) || !std::isfinite(lambda))
    throw std::invalid_argument("MomentVs: lambda " + std::to_string(lambda) + " must be finite and > 0");
  if (!(intrinsics.fx > 0 && intrinsics.fy > 0))
    throw std::invalid_argument("MomentVs: focal lengths (" + std::to_string(intrinsics.fx) + ", " +
                                std::to_string(intrinsics.fy) + ") must be > 0");
  if (const std::string problem = tag_observation_problem(goal); !problem.empty())
    throw std::invalid_argument("MomentVs: unusable goal tag observation: " + problem);

  // The goal references, from the goal polygon's own moments (vpMomentCommon's helpers).
  vpMomentObject goal_polygon(kMomentOrder);
  goal_polygon.setType(vpMomentObject::DENSE_POLYGON);
  std::vector<vpPoint> vertices = normalized_polygon(goal, intrinsics);
  try {
    goal_polygon.fromVector(vertices);
    impl_->reference.area = vpMomentCommon::getSurface(goal_polygon);
    impl_->reference.mu3 = vpMomentCommon::getMu3(goal_polygon);
    impl_->reference.alpha = vpMomentCommon::getAlpha(goal_polygon);
  } catch (const std::exception& e) {
    throw std::invalid_argument(std::string("MomentVs: ViSP could not compute the goal polygon's moments: ") +
                                e.what());
  }
  impl_->reference.depth = goal.camera_T_tag.translation().z();
  impl_->goal = std::make_unique<MomentDatabase>(impl_->reference);
  impl_->current = std::make_unique<MomentDatabase>(impl_->reference);
  const unsigned selection = invariant_selection(invariants_);
  goal_s_ = compute_features(*impl_->goal, goal, intrinsics_, selection, "MomentVs goal").s;

  // The task, as ViSP's moment-based servoing examples set it up: six features, current interaction
  // matrix (so the per-frame plane matters), camera velocity in the camera frame.
  vpServo& task = impl_->task;
  task.setServo(vpServo::EYEINHAND_CAMERA);
  task.setInteractionMatrixType(vpServo::CURRENT, vpServo::PSEUDO_INVERSE);
  task.setLambda(lambda_);
  vpFeatureMomentCommon& cur = impl_->current->features;
  vpFeatureMomentCommon& des = impl_->goal->features;
  task.addFeature(cur.getFeatureGravityNormalized(), des.getFeatureGravityNormalized());
  task.addFeature(cur.getFeatureAn(), des.getFeatureAn());
  task.addFeature(cur.getFeatureCInvariant(), des.getFeatureCInvariant(), selection);
  task.addFeature(cur.getFeatureAlpha(), des.getFeatureAlpha());
}

MomentVs::~MomentVs() = default;
MomentVs::MomentVs(MomentVs&&) noexcept = default;
MomentVs& MomentVs::operator=(MomentVs&&) noexcept = default;

MomentVs::Features MomentVs::features(const TagObservation& obs) const {
  MomentDatabase fresh(impl_->reference);
  return compute_features(fresh, obs, intrinsics_, invariant_selection(invariants_), "MomentVs::features");
}

CameraVelocityStep MomentVs::step(const TagObservation& current) {
  CameraVelocityStep out;
  try {
    compute_features(*impl_->current, current, intrinsics_, invariant_selection(invariants_), "MomentVs");
    const vpColVector v = impl_->task.computeControlLaw();
    const vpColVector e = impl_->task.getError();
    if (v.size() != 6)
      throw std::invalid_argument("MomentVs: vpServo returned " + std::to_string(v.size()) +
                                  " velocity components, expected 6");
    for (int i = 0; i < 6; ++i) out.camera_velocity(i) = v[i];
    out.feature_error = std::sqrt(e.sumSquare());
  } catch (const std::exception& e) {
    out = CameraVelocityStep{};
    out.why = e.what();
    return out;
  }
  if (!out.camera_velocity.allFinite()) {
    out.camera_velocity.setZero();
    out.why = "MomentVs: non-finite camera velocity";
    return out;
  }
  out.ok = true;
  return out;
}

}  // namespace wm::deploy
