#include "deploy/baselines/point_ibvs.h"

#include <cmath>
#include <stdexcept>
#include <string>

#include <Eigen/SVD>

namespace wm::deploy {

PointInteractionRow point_interaction_matrix(double x, double y, double Z) {
  if (!(Z > 0) || !std::isfinite(Z) || !std::isfinite(x) || !std::isfinite(y))
    throw std::invalid_argument("point_interaction_matrix: need finite x, y and depth Z > 0, got x " +
                                std::to_string(x) + ", y " + std::to_string(y) + ", Z " + std::to_string(Z));
  PointInteractionRow L;
  L << -1 / Z, 0, x / Z, x * y, -(1 + x * x), y,  //
      0, -1 / Z, y / Z, 1 + y * y, -x * y, -x;
  return L;
}

Eigen::MatrixXd pseudo_inverse(const Eigen::MatrixXd& m) {
  Eigen::JacobiSVD<Eigen::MatrixXd> svd(m, Eigen::ComputeThinU | Eigen::ComputeThinV);
  const Eigen::VectorXd& sigma = svd.singularValues();
  const double cutoff = sigma.size() > 0 ? 1e-6 * sigma(0) : 0;
  Eigen::VectorXd inverse_sigma = Eigen::VectorXd::Zero(sigma.size());
  for (Eigen::Index i = 0; i < sigma.size(); ++i)
    if (sigma(i) > cutoff) inverse_sigma(i) = 1 / sigma(i);
  return svd.matrixV() * inverse_sigma.asDiagonal() * svd.matrixU().transpose();
}

PointIbvs::PointIbvs(const Intrinsics& intrinsics, const TagObservation& goal, double lambda)
    : intrinsics_(intrinsics), lambda_(lambda) {
  if (!(lambda > 0) || !std::isfinite(lambda))
    throw std::invalid_argument("PointIbvs: lambda " + std::to_string(lambda) + " must be finite and > 0");
  if (!(intrinsics.fx > 0 && intrinsics.fy > 0))
    throw std::invalid_argument("PointIbvs: focal lengths (" + std::to_string(intrinsics.fx) + ", " +
                                std::to_string(intrinsics.fy) + ") must be > 0");
  if (const std::string problem = tag_observation_problem(goal); !problem.empty())
    throw std::invalid_argument("PointIbvs: unusable goal tag observation: " + problem);
  goal_s_ = features(goal).s;
}

PointIbvs::Features PointIbvs::features(const TagObservation& obs) const {
  if (const std::string problem = tag_observation_problem(obs); !problem.empty())
    throw std::invalid_argument("PointIbvs::features: " + problem);
  const Eigen::Vector3d plane = tag_plane_inverse_depth(obs.camera_T_tag);  // 1/Z = A x + B y + C
  Features f;
  for (int k = 0; k < 4; ++k) {
    const double x = (obs.corners[k].x() - intrinsics_.cx) / intrinsics_.fx;
    const double y = (obs.corners[k].y() - intrinsics_.cy) / intrinsics_.fy;
    const double inverse_depth = plane.dot(Eigen::Vector3d(x, y, 1));
    if (!(inverse_depth > 0))
      throw std::invalid_argument(
          "PointIbvs::features: corner " + std::to_string(k) +
          "'s ray meets the tag plane behind the camera (1/Z = " + std::to_string(inverse_depth) + ")");
    f.s.segment<2>(2 * k) << x, y;
    f.L.middleRows<2>(2 * k) = point_interaction_matrix(x, y, 1 / inverse_depth);
  }
  return f;
}

CameraVelocityStep PointIbvs::step(const TagObservation& current) const {
  CameraVelocityStep out;
  if (const std::string problem = tag_observation_problem(current); !problem.empty()) {
    out.why = "PointIbvs: " + problem;
    return out;
  }
  Features f;
  try {
    f = features(current);
  } catch (const std::invalid_argument& e) {
    out.why = e.what();
    return out;
  }
  const PointFeatures error = f.s - goal_s_;
  out.feature_error = error.norm();
  out.camera_velocity = -lambda_ * pseudo_inverse(f.L) * error;
  if (!out.camera_velocity.allFinite()) {
    out.camera_velocity.setZero();
    out.why = "PointIbvs: non-finite camera velocity";
    return out;
  }
  out.ok = true;
  return out;
}

}  // namespace wm::deploy
