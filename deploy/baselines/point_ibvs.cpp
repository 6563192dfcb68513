#include "deploy/baselines/point_ibvs.h"

#include <cmath>
#include <stdexcept>
#include <string>

#include <visp3/core/vpMatrix.h>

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

template <int Rows>
Eigen::Matrix<double, 6, Rows> pseudo_inverse(const Eigen::Matrix<double, Rows, 6>& m) {
  // ViSP's SVD pseudo-inverse, the one vpServo applies in Moment-VS, so both laws invert alike. (Eigen's own
  // decompositions would do, but GCC 12 reports false -Wmaybe-uninitialized in their AVX-512 kernels under
  // -march=native, GCC bug 105593.)
  vpMatrix visp_m(Rows, 6);
  for (int r = 0; r < Rows; ++r)
    for (int c = 0; c < 6; ++c) visp_m[r][c] = m(r, c);
  const vpMatrix visp_inverse = visp_m.pseudoInverse(1e-6);
  Eigen::Matrix<double, 6, Rows> inverse;
  for (int r = 0; r < 6; ++r)
    for (int c = 0; c < Rows; ++c) inverse(r, c) = visp_inverse[r][c];
  return inverse;
}

template Eigen::Matrix<double, 6, 6> pseudo_inverse<6>(const Eigen::Matrix<double, 6, 6>&);
template Eigen::Matrix<double, 6, 8> pseudo_inverse<8>(const Eigen::Matrix<double, 8, 6>&);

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
  // A plain loop, not error.norm(): GCC 12 flags Eigen's 8-wide AVX-512 reduction with a false
  // -Wmaybe-uninitialized (GCC bug 105593) under -march=native.
  double squared = 0;
  for (int i = 0; i < 8; ++i) squared += error(i) * error(i);
  out.feature_error = std::sqrt(squared);
  out.camera_velocity = -lambda_ * pseudo_inverse<8>(f.L) * error;
  if (!out.camera_velocity.allFinite()) {
    out.camera_velocity.setZero();
    out.why = "PointIbvs: non-finite camera velocity";
    return out;
  }
  out.ok = true;
  return out;
}

}  // namespace wm::deploy
