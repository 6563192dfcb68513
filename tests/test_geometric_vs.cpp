// The geometric baselines (paper §IV-B, SPEC §9): the point and moment interaction matrices against finite
// differences of the projection under a camera twist, closed-loop convergence of Moment-VS and 4-point IBVS
// in a camera-only kinematic simulation, the moments' blindness to quarter turns of the square tag, bad
// input, and the baselines' own ViSP AprilTag detector (corner order, pixel convention, PnP) on warped and
// rendered markers against the truth and the evaluator's OpenCV detector.
#include <gtest/gtest.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <limits>
#include <vector>

#include <Eigen/Geometry>
#include <opencv2/aruco.hpp>
#include <opencv2/imgproc.hpp>

#include "core/config.h"
#include "core/rng.h"
#include "deploy/baselines/camera_velocity.h"
#include "deploy/baselines/moment_vs.h"
#include "deploy/baselines/point_ibvs.h"
#include "deploy/baselines/tag_features.h"
#include "deploy/sim/renderer.h"
#include "deploy/tag_detector.h"

using namespace wm;
using namespace wm::deploy;

namespace {

constexpr double kTagSize = 0.066125;  // m, SPEC §3
constexpr double kDeg = M_PI / 180;

Intrinsics camera() { return Intrinsics{}; /* 640×480, fx 516.6, fy 516.8, cx 320, cy 240 */ }

// The rigid motion exp(ξ) of a twist ξ = (v, ω) held for unit time: rotation exp([ω]×), translation V v.
Pose se3_exp(const Twist& xi) {
  const Eigen::Vector3d v = xi.head<3>(), w = xi.tail<3>();
  const double theta = w.norm();
  Eigen::Matrix3d W;
  W << 0, -w.z(), w.y(), w.z(), 0, -w.x(), -w.y(), w.x(), 0;
  Eigen::Matrix3d V = Eigen::Matrix3d::Identity();
  Pose T = Pose::Identity();
  if (theta > 1e-12) {
    V += (1 - std::cos(theta)) / (theta * theta) * W +
         (theta - std::sin(theta)) / (theta * theta * theta) * W * W;
    T.linear() = Eigen::AngleAxisd(theta, w / theta).toRotationMatrix();
  }
  T.translation() = V * v;
  return T;
}

// The camera moves with twist ξ (its own frame) for dt in front of a static tag: the new camera←tag.
Pose move_camera(const Pose& camera_T_tag, const Twist& xi, double dt) {
  return se3_exp(xi * dt).inverse() * camera_T_tag;
}

Eigen::Vector2d project(const Intrinsics& K, const Eigen::Vector3d& X) {
  return {K.fx * X.x() / X.z() + K.cx, K.fy * X.y() / X.z() + K.cy};
}

// The exact observation of the tag at camera_T_tag: projected corners and the true pose.
TagObservation observe(const Pose& camera_T_tag, const Intrinsics& K = camera()) {
  TagObservation obs;
  const auto model = tag_corners_in_tag_frame(kTagSize);
  for (int k = 0; k < 4; ++k) obs.corners[k] = project(K, camera_T_tag * model[k]);
  obs.camera_T_tag = camera_T_tag;
  return obs;
}

// camera←tag with the tag facing the camera upright (tag z toward the camera, its y up in the image), then
// tilted by `tilt` about the in-plane axis at angle `axis_angle`, centred at `centre`.
Pose facing_tag(const Eigen::Vector3d& centre, double tilt, double axis_angle, double roll = 0) {
  Eigen::Matrix3d facing;
  facing << 1, 0, 0, 0, -1, 0, 0, 0, -1;
  Pose T = Pose::Identity();
  T.linear() = facing *
               Eigen::AngleAxisd(tilt, Eigen::Vector3d(std::cos(axis_angle), std::sin(axis_angle), 0))
                   .toRotationMatrix() *
               Eigen::AngleAxisd(roll, Eigen::Vector3d::UnitZ()).toRotationMatrix();
  T.translation() = centre;
  return T;
}

// The goal view of the convergence tests: the board tilted 30° toward the camera, 0.5 m away, a little off
// the optical axis, as an eye-to-hand camera sees a flange-mounted board.
Pose goal_pose() { return facing_tag(Eigen::Vector3d(0.02, -0.015, 0.5), 30 * kDeg, 20 * kDeg); }

// The start: the camera orbits the tag centre by `angle` about `axis` (goal camera frame), then shifts by
// `shift` (m): tag still in view, a pose error in all six degrees of freedom.
Pose displaced(const Pose& goal, double angle, const Eigen::Vector3d& axis, const Eigen::Vector3d& shift) {
  Pose about_centre = Pose::Identity();
  about_centre.linear() = Eigen::AngleAxisd(angle, axis.normalized()).toRotationMatrix();
  const Eigen::Vector3d c = goal.translation();
  about_centre.translation() = c - about_centre.linear() * c + shift;
  return about_centre * goal;
}

// max |a − b| over all coefficients, as a plain loop: GCC 12 flags Eigen's AVX-512 reductions of 8-wide
// blocks with a false -Wmaybe-uninitialized (GCC bug 105593) under -march=native.
template <typename A, typename B>
double max_abs_difference(const A& a, const B& b) {
  double m = 0;
  for (Eigen::Index r = 0; r < a.rows(); ++r)
    for (Eigen::Index c = 0; c < a.cols(); ++c) m = std::max(m, std::abs(a(r, c) - b(r, c)));
  return m;
}

double corner_rmse(const TagObservation& a, const TagObservation& b) {
  double sum = 0;
  for (int k = 0; k < 4; ++k) sum += (a.corners[k] - b.corners[k]).squaredNorm();
  return std::sqrt(sum / 4);
}

double rotation_angle(const Eigen::Matrix3d& R) { return Eigen::AngleAxisd(R).angle(); }

bool in_image(const TagObservation& obs, const Intrinsics& K = camera()) {
  for (const auto& c : obs.corners)
    if (c.x() < 0 || c.y() < 0 || c.x() > K.width - 1 || c.y() > K.height - 1) return false;
  return true;
}

// Central differences of features(camera_T_tag) under a camera twist along each axis: column i ≈ ∂s/∂ξ_i.
template <int N, typename FeatureFn>
Eigen::Matrix<double, N, 6> numeric_interaction(const Pose& camera_T_tag, FeatureFn features, double eps) {
  Eigen::Matrix<double, N, 6> L;
  for (int i = 0; i < 6; ++i) {
    Twist xi = Twist::Zero();
    xi(i) = 1;
    L.col(i) =
        (features(move_camera(camera_T_tag, xi, eps)) - features(move_camera(camera_T_tag, xi, -eps))) /
        (2 * eps);
  }
  return L;
}

struct ClosedLoopResult {
  double initial_rmse = 0, final_rmse = 0, translation_error = 0, rotation_error = 0;
  double final_feature_error = NAN;  // ‖s − s*‖ at the end
  bool always_ok = true, always_in_view = true;
  int steps_to_1px = -1;
};

// Integrates the camera pose with the law's twist, dt = 0.2 s, from exact observations of a static tag.
template <typename Law>
ClosedLoopResult run_closed_loop(Law& law, const Pose& goal, Pose camera_T_tag, int steps) {
  const TagObservation goal_obs = observe(goal);
  ClosedLoopResult r;
  r.initial_rmse = corner_rmse(observe(camera_T_tag), goal_obs);
  for (int k = 0; k < steps; ++k) {
    const TagObservation obs = observe(camera_T_tag);
    r.always_in_view = r.always_in_view && in_image(obs);
    if (r.steps_to_1px < 0 && corner_rmse(obs, goal_obs) < 1) r.steps_to_1px = k;
    const CameraVelocityStep step = law.step(obs);
    if (!step.ok) {
      r.always_ok = false;
      ADD_FAILURE() << "step " << k << ": " << step.why;
      break;
    }
    camera_T_tag = move_camera(camera_T_tag, step.camera_velocity, 0.2);
  }
  r.final_rmse = corner_rmse(observe(camera_T_tag), goal_obs);
  r.final_feature_error = law.step(observe(camera_T_tag)).feature_error;
  r.translation_error = (camera_T_tag.translation() - goal.translation()).norm();
  r.rotation_error = rotation_angle(camera_T_tag.linear() * goal.linear().transpose());
  return r;
}

void print_result(const char* name, const ClosedLoopResult& r) {
  std::printf(
      "%s: corner RMSE %.1f px -> %.2e px (below 1 px after %d steps), pose error %.2e m, %.2e deg%s\n", name,
      r.initial_rmse, r.final_rmse, r.steps_to_1px, r.translation_error, r.rotation_error / kDeg,
      r.always_in_view ? "" : " (tag left the image on the way)");
}

}  // namespace

// ---- interaction matrices ---------------------------------------------------------------------------------

TEST(PointIbvs, InteractionMatrixMatchesFiniteDifferencesOfTheProjection) {
  Rng rng(7);
  for (int trial = 0; trial < 20; ++trial) {
    const Eigen::Vector3d X(rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(0.3, 1.5));
    // Camera motion with the points static: a point in the moved camera's frame is exp(εξ)⁻¹ X.
    auto normalized = [&](const Pose& camera_T_scene) {
      const Eigen::Vector3d Xc = camera_T_scene * X;
      return Eigen::Vector2d(Xc.x() / Xc.z(), Xc.y() / Xc.z());
    };
    const Eigen::Matrix<double, 2, 6> numeric = numeric_interaction<2>(Pose::Identity(), normalized, 1e-6);
    const PointInteractionRow analytic = point_interaction_matrix(X.x() / X.z(), X.y() / X.z(), X.z());
    EXPECT_LT(max_abs_difference(analytic, numeric), 1e-6) << "point " << X.transpose();
  }
}

TEST(PointIbvs, FeaturesUseTheTagPlaneDepthOfEachCorner) {
  // The law's L for a tilted tag (each corner's depth from the PnP plane) against finite differences of the
  // four projected corners: checks the plane 1/Z = Ax + By + C and the normalization, not just the formula.
  const PointIbvs ibvs(camera(), observe(goal_pose()));
  for (const Pose& pose : {goal_pose(), facing_tag(Eigen::Vector3d(-0.1, 0.05, 0.8), 50 * kDeg, 1.2, 0.7),
                           facing_tag(Eigen::Vector3d(0.05, 0.08, 0.35), 15 * kDeg, -2.0, -2.5)}) {
    auto s_of = [&](const Pose& p) { return PointIbvs::Features(ibvs.features(observe(p))).s; };
    const Eigen::Matrix<double, 8, 6> numeric = numeric_interaction<8>(pose, s_of, 1e-6);
    const PointIbvs::Features f = ibvs.features(observe(pose));
    EXPECT_LT(max_abs_difference(f.L, numeric), 1e-6) << "pose\n" << pose.matrix();
  }
}

TEST(MomentVs, InteractionMatrixFromVispMatchesFiniteDifferencesOfTheFeatures) {
  // ViSP's analytic L of (xn, yn, an, Sx, Sy, α) for the tag polygon, with the plane we feed it from the
  // pose, against central differences of the features of the re-projected polygon under each camera twist.
  MomentVs moment_vs(camera(), observe(goal_pose()));
  for (const Pose& pose : {goal_pose(), facing_tag(Eigen::Vector3d(-0.08, 0.04, 0.7), 40 * kDeg, 1.2, 0.3),
                           facing_tag(Eigen::Vector3d(0.04, 0.06, 0.4), 25 * kDeg, -2.0, -0.4)}) {
    auto s_of = [&](const Pose& p) { return MomentVs::Features(moment_vs.features(observe(p))).s; };
    const Eigen::Matrix<double, 6, 6> numeric = numeric_interaction<6>(pose, s_of, 1e-6);
    const MomentVs::Features f = moment_vs.features(observe(pose));
    // ViSP 3.5 quirk: for a dense polygon its ∂xn/∂vx is −an C − A xn − B yn, where the derivative (and the
    // x↔y mirror of its own ∂yn/∂vy = −an C − A xn − B yn/2) has −A xn/2. We keep ViSP's matrix (the baseline
    // is "ViSP's Moment-VS"); the test pins the difference down to exactly that term, which also checks A.
    const double A = tag_plane_inverse_depth(pose).x(), xn = f.s(0);
    EXPECT_NEAR(f.L(0, 0) - numeric(0, 0), -0.5 * A * xn, 1e-6)
        << "ViSP " << f.L(0, 0) << ", numeric " << numeric(0, 0);
    Eigen::Matrix<double, 6, 6> visp = f.L;
    visp(0, 0) -= -0.5 * A * xn;
    for (int r = 0; r < 6; ++r) {
      const double scale = std::max(numeric.row(r).cwiseAbs().maxCoeff(), 1e-3);
      EXPECT_LT((visp.row(r) - numeric.row(r)).cwiseAbs().maxCoeff(), 1e-5 * scale)
          << "feature row " << r << "\nViSP    " << f.L.row(r) << "\nnumeric " << numeric.row(r);
    }
  }
}

TEST(MomentVs, StepIsTheClassicLawOnViSPFeatures) {
  // vpServo (EYEINHAND_CAMERA, CURRENT, pseudo-inverse) gives v = −λ L⁺ (s − s*) with α's error wrapped.
  const Pose goal = goal_pose();
  MomentVs moment_vs(camera(), observe(goal), 0.4);
  const TagObservation obs = observe(displaced(goal, 12 * kDeg, {1, -2, 0.5}, {0.03, 0.01, -0.04}));
  const MomentVs::Features f = moment_vs.features(obs);
  MomentFeatureVector e = f.s - moment_vs.goal_features();
  e(5) = std::remainder(e(5), 2 * M_PI);
  const Twist expected = -0.4 * pseudo_inverse<6>(f.L) * e;
  const CameraVelocityStep step = moment_vs.step(obs);
  ASSERT_TRUE(step.ok) << step.why;
  EXPECT_LT((step.camera_velocity - expected).norm(), 1e-9 * expected.norm())
      << step.camera_velocity.transpose();
  EXPECT_NEAR(step.feature_error, e.norm(), 1e-12);
  // At the goal: zero error, zero velocity.
  const CameraVelocityStep at_goal = moment_vs.step(observe(goal));
  ASSERT_TRUE(at_goal.ok) << at_goal.why;
  EXPECT_LT(at_goal.feature_error, 1e-12);
  EXPECT_LT(at_goal.camera_velocity.norm(), 1e-12);
}

// ---- closed loop
// --------------------------------------------------------------------------------------------

struct Displacement {
  const char* name;
  double angle;
  Eigen::Vector3d axis, shift;
};

class ClosedLoop : public ::testing::TestWithParam<Displacement> {};

TEST_P(ClosedLoop, BothLawsConvergeToTheGoalPose) {
  const Displacement d = GetParam();
  const Pose goal = goal_pose();
  const Pose start = displaced(goal, d.angle, d.axis, d.shift);
  ASSERT_TRUE(in_image(observe(start))) << "the start must see the tag";
  {
    PointIbvs ibvs(camera(), observe(goal), 0.4);
    const ClosedLoopResult r = run_closed_loop(ibvs, goal, start, 200);
    print_result((std::string("PointIbvs ") + d.name).c_str(), r);
    EXPECT_TRUE(r.always_ok);
    EXPECT_GT(r.initial_rmse, 20);
    EXPECT_LT(r.final_rmse, 1.0);
    EXPECT_LT(r.translation_error, 1e-3);
    EXPECT_LT(r.rotation_error, 0.1 * kDeg);
  }
  {
    MomentVs moment_vs(camera(), observe(goal), 0.4);
    const ClosedLoopResult r = run_closed_loop(moment_vs, goal, start, 200);
    print_result((std::string("MomentVs  ") + d.name).c_str(), r);
    EXPECT_TRUE(r.always_ok);
    EXPECT_LT(r.final_rmse, 1.0);
    EXPECT_LT(r.translation_error, 1e-3);
    EXPECT_LT(r.rotation_error, 0.1 * kDeg);
  }
  {
    // For the record only: the P_x, P_y invariants on the same run (their rows vanish at a symmetric shape).
    MomentVs moment_vs(camera(), observe(goal), 0.4, MomentInvariants::kPxPy);
    const ClosedLoopResult r = run_closed_loop(moment_vs, goal, start, 200);
    print_result((std::string("MomentVs Px,Py ") + d.name).c_str(), r);
  }
}

INSTANTIATE_TEST_SUITE_P(
    Displacements, ClosedLoop,
    ::testing::Values(Displacement{"5cm_10deg", 10 * kDeg, {1, 2, 1}, {0.03, -0.024, 0.032}},
                      Displacement{"19cm_30deg", 30 * kDeg, {-0.3, 0.8, 1}, {0.12, 0.08, -0.12}},
                      Displacement{
                          "19cm_30deg_about_the_optical_axis", 30 * kDeg, {0, 0, 1}, {0.12, -0.096, 0.128}}),
    [](const ::testing::TestParamInfo<Displacement>& info) { return std::string(info.param.name); });

TEST(MomentVs, CanSettleAQuarterTurnOffWherePointIbvsConverges) {
  // The same symmetry in closed loop: from this 30° / 19 cm start Moment-VS drives the features to the goal's
  // (zero feature error) with the camera turned 90° about the tag normal, while 4-point IBVS reaches the
  // goal. (Of 10 such 30° / 19 cm starts, Moment-VS reached the goal from 5, a quarter turn from 3, a
  // fronto-parallel singularity from 1; 4-point IBVS from 9.)
  const Pose goal = goal_pose();
  const Pose start = displaced(goal, 30 * kDeg, {-1, -2, 1}, {0.12, -0.096, 0.128});
  MomentVs moment_vs(camera(), observe(goal));
  const ClosedLoopResult moments = run_closed_loop(moment_vs, goal, start, 200);
  print_result("MomentVs  quarter-turn start", moments);
  EXPECT_LT(moments.final_feature_error, 1e-6);
  EXPECT_NEAR(moments.rotation_error, 90 * kDeg, 0.1 * kDeg);
  EXPECT_GT(moments.final_rmse, 50);
  PointIbvs ibvs(camera(), observe(goal));
  const ClosedLoopResult points = run_closed_loop(ibvs, goal, start, 200);
  print_result("PointIbvs quarter-turn start", points);
  EXPECT_LT(points.final_rmse, 1.0);
}

TEST(MomentVs, FeaturesCannotTellQuarterTurnsOfTheSquareTag) {
  // A method property the harness will meet: the tag turned by 90° about its normal covers the same image
  // region, so the moment features (and their error) are unchanged while the corners are far off. The point
  // law sees the difference.
  const Pose goal = goal_pose();
  Pose turned = goal;
  turned.linear() = goal.linear() * Eigen::AngleAxisd(M_PI / 2, Eigen::Vector3d::UnitZ()).toRotationMatrix();
  MomentVs moment_vs(camera(), observe(goal));
  const CameraVelocityStep step = moment_vs.step(observe(turned));
  ASSERT_TRUE(step.ok) << step.why;
  EXPECT_LT(step.feature_error, 1e-9);
  EXPECT_GT(corner_rmse(observe(turned), observe(goal)), 20);
  const PointIbvs ibvs(camera(), observe(goal));
  EXPECT_GT(ibvs.step(observe(turned)).feature_error, 0.05);
}

// ---- bad input
// ----------------------------------------------------------------------------------------------

TEST(GeometricVs, RejectsUnusableInputWithAReason) {
  const TagObservation goal = observe(goal_pose());
  // A fronto-parallel square: isotropic second moments, α and S_x, S_y undefined.
  const TagObservation square = observe(facing_tag(Eigen::Vector3d(0, 0, 0.5), 0, 0));
  EXPECT_THROW(MomentVs(camera(), square), std::invalid_argument);
  EXPECT_NO_THROW(PointIbvs(camera(), square));  // points do not care
  EXPECT_THROW(MomentVs(camera(), goal, 0.0), std::invalid_argument);
  EXPECT_THROW(PointIbvs(camera(), goal, -1.0), std::invalid_argument);
  TagObservation collapsed = goal;
  collapsed.corners[2] = collapsed.corners[1];
  EXPECT_THROW(PointIbvs(camera(), collapsed), std::invalid_argument);
  EXPECT_THROW(MomentVs(camera(), collapsed), std::invalid_argument);

  MomentVs moment_vs(camera(), goal);
  PointIbvs ibvs(camera(), goal);
  TagObservation nan_corner = goal;
  nan_corner.corners[3].x() = std::numeric_limits<double>::quiet_NaN();
  TagObservation mirrored = goal;  // reversed order: a mirror image or the back of the tag
  std::reverse(mirrored.corners.begin(), mirrored.corners.end());
  TagObservation behind = goal;
  behind.camera_T_tag.translation().z() = -0.5;
  for (const TagObservation& bad : {nan_corner, mirrored, behind, collapsed}) {
    for (const CameraVelocityStep& step : {moment_vs.step(bad), ibvs.step(bad)}) {
      EXPECT_FALSE(step.ok);
      EXPECT_FALSE(step.why.empty());
      EXPECT_EQ(step.camera_velocity, Twist::Zero());
    }
  }
  // The law still works after rejected frames.
  EXPECT_TRUE(moment_vs.step(goal).ok);
}

// ---- the baselines' own tag detector
// ------------------------------------------------------------------------

namespace {

// An image of tag 36h11 id 0 at camera_T_tag, drawn by warping the OpenCV marker bitmap (with its white quiet
// zone) through the plane homography, 4× supersampled and box-filtered; background grey 150.
cv::Mat warped_tag_image(const Pose& camera_T_tag, const Intrinsics& K) {
  constexpr int kMarkerPx = 400, kMargin = 80, kTexPx = kMarkerPx + 2 * kMargin, kSuper = 4;
  cv::Mat marker, texture(kTexPx, kTexPx, CV_8U, cv::Scalar(255));
  cv::aruco::drawMarker(cv::aruco::getPredefinedDictionary(cv::aruco::DICT_APRILTAG_36h11), 0, kMarkerPx,
                        marker, 1);
  marker.copyTo(texture(cv::Rect(kMargin, kMargin, kMarkerPx, kMarkerPx)));
  // Texel (u, v) (centres at integers) → tag plane (X, Y) in m: the marker spans texel edges kMargin − 0.5 to
  // kMargin + kMarkerPx − 0.5, its centre (kTexPx − 1) / 2; row 0 is the bitmap's top (tag +y).
  const double m_per_texel = kTagSize / kMarkerPx, centre = (kTexPx - 1) / 2.0;
  Eigen::Matrix3d texel_to_plane;
  texel_to_plane << m_per_texel, 0, -m_per_texel * centre, 0, -m_per_texel, m_per_texel * centre, 0, 0, 1;
  Eigen::Matrix3d plane_to_image, Kmat, supersample;
  plane_to_image << camera_T_tag.linear().col(0), camera_T_tag.linear().col(1), camera_T_tag.translation();
  Kmat << K.fx, 0, K.cx, 0, K.fy, K.cy, 0, 0, 1;
  // Pixel centre u of the 1× image is pixel centre kSuper u + (kSuper − 1) / 2 of the supersampled one.
  supersample << kSuper, 0, (kSuper - 1) / 2.0, 0, kSuper, (kSuper - 1) / 2.0, 0, 0, 1;
  const Eigen::Matrix3d H = supersample * Kmat * plane_to_image * texel_to_plane;
  cv::Mat Hcv(3, 3, CV_64F);
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) Hcv.at<double>(r, c) = H(r, c);
  cv::Mat big, grey, rgb;
  cv::warpPerspective(texture, big, Hcv, cv::Size(K.width * kSuper, K.height * kSuper), cv::INTER_LINEAR,
                      cv::BORDER_CONSTANT, cv::Scalar(150));
  cv::resize(big, grey, cv::Size(K.width, K.height), 0, 0, cv::INTER_AREA);
  cv::cvtColor(grey, rgb, cv::COLOR_GRAY2RGB);
  return rgb;
}

}  // namespace

TEST(BaselineTagDetector, WarpedMarkerCornersInOrderWithinAPixel) {
  const Intrinsics K = camera();
  BaselineTagDetector detector(K);
  TagDetector evaluator(K, kTagSize);
  // In-plane rolls of 0, 90, 180, 270° (+ a little) check that the corner identities follow the bitmap.
  const std::vector<Pose> poses = {
      facing_tag(Eigen::Vector3d(0.0, 0.0, 0.45), 10 * kDeg, 0.3, 0.05),
      facing_tag(Eigen::Vector3d(0.08, -0.05, 0.6), 35 * kDeg, 1.0, M_PI / 2 + 0.1),
      facing_tag(Eigen::Vector3d(-0.1, 0.06, 0.7), 45 * kDeg, 2.5, M_PI - 0.2),
      facing_tag(Eigen::Vector3d(0.05, 0.08, 0.5), 25 * kDeg, -1.0, -M_PI / 2 + 0.3),
      facing_tag(Eigen::Vector3d(-0.2, -0.12, 1.2), 20 * kDeg, 0.7, 2.0),
  };
  double bias_u = 0, bias_v = 0, max_error = 0, max_vs_evaluator = 0;
  for (size_t i = 0; i < poses.size(); ++i) {
    const TagObservation truth = observe(poses[i]);
    const cv::Mat image = warped_tag_image(poses[i], K);
    const std::optional<TagObservation> det = detector.detect(image);
    ASSERT_TRUE(det.has_value()) << "pose " << i;
    const std::optional<TagDetection> reference = evaluator.detect(image);
    ASSERT_TRUE(reference.has_value()) << "pose " << i;
    for (int k = 0; k < 4; ++k) {
      const Eigen::Vector2d d = det->corners[k] - truth.corners[k];
      EXPECT_LT(d.norm(), 1.0) << "pose " << i << " corner " << k;
      bias_u += d.x() / (4.0 * poses.size()), bias_v += d.y() / (4.0 * poses.size());
      max_error = std::max(max_error, d.norm());
      const Eigen::Vector2d e =
          det->corners[k] - Eigen::Vector2d(reference->corners[k].x, reference->corners[k].y);
      EXPECT_LT(e.norm(), 1.0) << "pose " << i << " corner " << k << " vs the evaluator";
      max_vs_evaluator = std::max(max_vs_evaluator, e.norm());
    }
    // PnP pose against the truth.
    const double z = poses[i].translation().z();
    EXPECT_LT((det->camera_T_tag.translation() - poses[i].translation()).norm(), 0.01 * z) << "pose " << i;
    EXPECT_LT(rotation_angle(det->camera_T_tag.linear() * poses[i].linear().transpose()), 3 * kDeg)
        << "pose " << i;
  }
  std::printf(
      "warped markers: max corner error %.3f px, mean offset (%.3f, %.3f) px, max vs evaluator %.3f px\n",
      max_error, bias_u, bias_v, max_vs_evaluator);
  // A pixel-convention mistake (AprilTag's half-pixel centres) would show as a common +0.5 px shift.
  EXPECT_LT(std::hypot(bias_u, bias_v), 0.15);
}

TEST(BaselineTagDetector, NoTagNoDetection) {
  const Intrinsics K = camera();
  BaselineTagDetector detector(K);
  cv::Mat flat(K.height, K.width, CV_8UC3, cv::Scalar(120, 130, 140));
  EXPECT_FALSE(detector.detect(flat).has_value());
  cv::Mat noise(K.height, K.width, CV_8UC3);
  cv::randu(noise, cv::Scalar::all(0), cv::Scalar::all(255));
  cv::GaussianBlur(noise, noise, cv::Size(5, 5), 1.5);
  EXPECT_FALSE(detector.detect(noise).has_value());
  // A different tag id is not ours.
  BaselineTagDetector other_id(K, kTagSize, 1);
  EXPECT_FALSE(other_id.detect(warped_tag_image(goal_pose(), K)).has_value());
  EXPECT_THROW(detector.detect(cv::Mat(10, 10, CV_32F, cv::Scalar(0))), std::invalid_argument);
  EXPECT_THROW(BaselineTagDetector(K, 0.0), std::invalid_argument);
}

TEST(BaselineTagDetector, AgreesWithTheRenderersTruthAndTheEvaluator) {
  // Frames of the simulated rig (textured background, noise, blur, anti-aliased tag): the corners the
  // baselines measure agree with the ground truth and with the evaluator's OpenCV detector, corner by corner.
  ConfigReader reader = ConfigReader::from_string("{}", "test.json");
  const SceneConfig cfg = parse_scene_config(reader);
  const Renderer renderer(cfg);
  BaselineTagDetector detector(cfg.intrinsics, cfg.tag_size);
  TagDetector evaluator(cfg.intrinsics, cfg.tag_size);
  Rng rng(99);
  int in_view = 0, detected = 0;
  std::vector<double> errors;
  double bias_u = 0, bias_v = 0, max_vs_evaluator = 0, detect_seconds = 0;
  for (int i = 0; i < 40; ++i) {
    const double z = rng.uniform(0.5, 1.2);
    const Pose cam_T_board =
        facing_tag(Eigen::Vector3d(rng.uniform(-0.25, 0.25) * z, rng.uniform(-0.18, 0.18) * z, z),
                   rng.uniform(0, 45 * kDeg), rng.uniform(0, 2 * M_PI), rng.uniform(0, 2 * M_PI));
    SceneState state;
    state.target_pose = renderer.camera_pose() * cam_T_board;
    const RenderOutput out = renderer.render(state, 500 + i);
    if (!out.tag_in_view) continue;
    ++in_view;
    const auto t0 = std::chrono::steady_clock::now();
    const std::optional<TagObservation> det = detector.detect(out.rgb);
    detect_seconds += std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    if (!det) continue;
    ++detected;
    const std::optional<TagDetection> reference = evaluator.detect(out.rgb);
    for (int k = 0; k < 4; ++k) {
      const Eigen::Vector2d d = det->corners[k] - Eigen::Vector2d(out.tag_corners[k].x, out.tag_corners[k].y);
      errors.push_back(d.norm());
      bias_u += d.x(), bias_v += d.y();
      if (reference) {
        const Eigen::Vector2d e =
            det->corners[k] - Eigen::Vector2d(reference->corners[k].x, reference->corners[k].y);
        max_vs_evaluator = std::max(max_vs_evaluator, e.norm());
      }
    }
  }
  ASSERT_GE(in_view, 25);
  std::sort(errors.begin(), errors.end());
  const double median = errors.empty() ? NAN : errors[errors.size() / 2];
  const double max_error = errors.empty() ? NAN : errors.back();
  bias_u /= std::max<size_t>(errors.size(), 1), bias_v /= std::max<size_t>(errors.size(), 1);
  std::printf(
      "rendered frames: tag in view %d, detected %d, median corner error %.3f px, max %.3f px, mean offset "
      "(%.3f, %.3f) px, max vs evaluator %.3f px, %.1f ms per detection\n",
      in_view, detected, median, max_error, bias_u, bias_v, max_vs_evaluator,
      1e3 * detect_seconds / std::max(in_view, 1));
  EXPECT_GE(detected, 0.9 * in_view);
  EXPECT_LT(median, 0.5);
  EXPECT_LT(max_error, 2.0);  // a wrong corner order would be tens of pixels
  EXPECT_LT(std::hypot(bias_u, bias_v), 0.15);
  EXPECT_LT(max_vs_evaluator, 2.0);
}
