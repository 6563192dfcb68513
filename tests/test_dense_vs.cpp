// The ViT-VS-E2H baseline's image-space law (deploy/baselines/dense_correspondence_vs.h): the point
// interaction matrix against the pinhole projection, mutual-nearest-neighbour correspondences on a known
// image shift, static background removal by depth, and camera-only closed-loop convergence on the
// simulator's renderer (the target moved by the opposite of the commanded camera twist, as eye-to-hand).
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <memory>
#include <vector>

#include <Eigen/Geometry>
#include <opencv2/imgproc.hpp>

#include "core/rng.h"
#include "deploy/baselines/dense_correspondence_vs.h"
#include "deploy/perception/oriented_gradient_backbone.h"
#include "deploy/sim/renderer.h"

using namespace wm;
using namespace wm::deploy;

namespace {

Eigen::Matrix3d hat(const Eigen::Vector3d& w) {
  Eigen::Matrix3d m;
  m << 0, -w.z(), w.y(), w.z(), 0, -w.x(), -w.y(), w.x(), 0;
  return m;
}

// SE(3) exponential of a twist (v, ω) held for unit time: the pose of the moved camera in the old one.
Pose se3_exp(const Twist& xi) {
  const Eigen::Vector3d v = xi.head<3>(), w = xi.tail<3>();
  const double theta = w.norm();
  const Eigen::Matrix3d W = hat(w);
  Eigen::Matrix3d V = Eigen::Matrix3d::Identity();
  Pose p = Pose::Identity();
  if (theta > 1e-12) {
    V += (1 - std::cos(theta)) / (theta * theta) * W +
         (theta - std::sin(theta)) / (theta * theta * theta) * W * W;
    p.linear() = Eigen::AngleAxisd(theta, w / theta).toRotationMatrix();
  }
  p.translation() = V * v;
  return p;
}

Eigen::Vector2d project(const Eigen::Vector3d& X) { return {X.x() / X.z(), X.y() / X.z()}; }

double rotation_angle(const Eigen::Matrix3d& R) { return Eigen::AngleAxisd(R).angle(); }

// A smooth random texture (CV_8UC3 RGB), side × side px: blurred noise at two scales, so every cell of the
// 32×32 grid sees gradients.
cv::Mat texture(int width, int height, uint64_t seed) {
  cv::Mat noise(height, width, CV_32FC3), fine(height, width, CV_32FC3);
  cv::RNG rng(seed);
  rng.fill(noise, cv::RNG::NORMAL, 0, 1);
  rng.fill(fine, cv::RNG::NORMAL, 0, 1);
  cv::GaussianBlur(noise, noise, cv::Size(0, 0), 6);
  cv::GaussianBlur(fine, fine, cv::Size(0, 0), 1.5);
  cv::Mat t = noise * 3.0 + fine * 0.6;
  cv::Mat out;
  cv::normalize(t, t, 0, 255, cv::NORM_MINMAX);
  t.convertTo(out, CV_8UC3);
  return out;
}

std::unique_ptr<nn::Backbone> default_backbone() { return std::make_unique<OrientedGradientBackbone>(); }

// cam←board with the board facing the camera upright (board +z toward the camera, +y toward image up).
Eigen::Matrix3d facing_camera() {
  Eigen::Matrix3d R;
  R << 1, 0, 0, 0, -1, 0, 0, 0, -1;
  return R;
}

}  // namespace

TEST(DenseVs, PointInteractionMatrixMatchesProjectionDerivative) {
  Rng rng(7);
  for (int trial = 0; trial < 50; ++trial) {
    const Eigen::Vector3d X(rng.uniform(-0.4, 0.4), rng.uniform(-0.3, 0.3), rng.uniform(0.4, 2.0));
    Twist xi;
    for (int i = 0; i < 6; ++i) xi[i] = rng.uniform(-1, 1);
    // A static point seen from a camera moving with twist ξ: at time t the point is camera(t)⁻¹ · X.
    const double h = 1e-5;
    const Eigen::Vector2d forward = project(se3_exp(xi * h).inverse() * X),
                          backward = project(se3_exp(-xi * h).inverse() * X);
    const Eigen::Vector2d numeric = (forward - backward) / (2 * h);
    const Eigen::Vector2d p = project(X);
    const Eigen::Vector2d analytic = point_interaction_matrix(p.x(), p.y(), X.z()) * xi;
    EXPECT_LT((numeric - analytic).norm(), 1e-6 * (1 + analytic.norm())) << "trial " << trial;
    // The same derivative from the point kinematics Ẋ = −v − ω × X.
    const Eigen::Vector3d Xdot = -xi.head<3>() - xi.tail<3>().cross(X);
    const Eigen::Vector2d chain(Xdot.x() / X.z() - X.x() * Xdot.z() / (X.z() * X.z()),
                                Xdot.y() / X.z() - X.y() * Xdot.z() / (X.z() * X.z()));
    EXPECT_LT((chain - analytic).norm(), 1e-9 * (1 + analytic.norm())) << "trial " << trial;
  }
}

TEST(DenseVs, MutualMatchesRecoverAKnownImageShift) {
  const Intrinsics k;
  const cv::Point shift(23, -17);  // px, current minus goal
  const cv::Rect goal_patch(170, 130, 300, 220);
  const cv::Mat tex = texture(goal_patch.width, goal_patch.height, 11);
  cv::Mat goal(k.height, k.width, CV_8UC3, cv::Scalar(128, 128, 128)), current = goal.clone();
  tex.copyTo(goal(goal_patch));
  tex.copyTo(current(goal_patch + shift));
  // The patch is a plane at 1 m; the plain grey around it has no geometry (depth 0).
  cv::Mat depth(k.height, k.width, CV_32F, cv::Scalar(0));
  depth(goal_patch + shift).setTo(1.0);

  for (const bool subcell : {false, true}) {
    DenseCorrespondenceVsOptions opt;
    opt.subcell = subcell;
    DenseCorrespondenceVs law(default_backbone(), k, goal, opt);
    const CameraVelocityStep out = law.step(current, depth);
    ASSERT_TRUE(out.ok) << out.why;
    const auto& matches = law.correspondences();
    // The patch covers 15×15 cells; most interior ones are distinctive.
    EXPECT_GE(matches.size(), 60u) << "subcell " << subcell;
    const double cell_w = k.width / 32.0, cell_h = k.height / 32.0;
    int within_cell = 0;
    std::vector<double> errors;
    for (const DenseCorrespondence& m : matches) {
      const double ex = m.current_px.x - m.goal_px.x - shift.x, ey = m.current_px.y - m.goal_px.y - shift.y;
      within_cell += std::abs(ex) <= cell_w && std::abs(ey) <= cell_h;
      errors.push_back(std::hypot(ex, ey));
      EXPECT_NEAR(m.depth, 1.0, 1e-6);
      EXPECT_TRUE(goal_patch.contains(cv::Point(int(m.goal_px.x), int(m.goal_px.y))));
    }
    std::sort(errors.begin(), errors.end());
    const double median_error = errors[errors.size() / 2];
    std::printf(
        "subcell %d: %zu matches (%d mutual), %.0f%% within a cell of the shift, median error %.1f px\n",
        int(subcell), matches.size(), law.counts().mutual, 100.0 * within_cell / double(matches.size()),
        median_error);
    EXPECT_GE(within_cell, int(0.9 * double(matches.size()))) << "subcell " << subcell;
    // Patch centres are 20×15 px apart: a shift of (23, −17) is (1.15, −1.13) cells, so the nearest cell
    // is off by about (3, 2) px; sub-cell refinement must do at least as well.
    EXPECT_LT(median_error, subcell ? 4.0 : 6.0);

    // The command moves the camera so the points flow back toward the goal: the predicted image motion of
    // the patch centre is about −λ (s − s*).
    const cv::Point2d centre =
        (goal_patch + shift).tl() + cv::Point(goal_patch.width / 2, goal_patch.height / 2);
    const Eigen::Vector2d flow =
        point_interaction_matrix((centre.x - k.cx) / k.fx, (centre.y - k.cy) / k.fy, 1.0) *
        out.camera_velocity;
    const Eigen::Vector2d expected = -opt.gain * Eigen::Vector2d(shift.x / k.fx, shift.y / k.fy);
    EXPECT_LT((flow - expected).norm(), 0.25 * expected.norm()) << "flow " << flow.transpose();
    EXPECT_NEAR(out.feature_error,
                std::sqrt(double(matches.size())) * std::hypot(shift.x / k.fx, shift.y / k.fy),
                0.15 * out.feature_error);
  }
}

// Eye-to-hand: a textured wall that stays put while the target moves. With a depth inside the window its
// correspondences (zero displacement) vote against any motion and shrink the command; bounding the depth
// window to the working volume, as the law's options do, removes them.
TEST(DenseVs, StaticBackgroundIsRemovedByTheDepthWindow) {
  const Intrinsics k;
  const cv::Point shift(18, 12);
  const cv::Rect goal_patch(220, 160, 200, 160);
  const cv::Mat wall = texture(k.width, k.height, 3), tex = texture(goal_patch.width, goal_patch.height, 5);
  cv::Mat goal = wall.clone(), current = wall.clone();
  tex.copyTo(goal(goal_patch));
  tex.copyTo(current(goal_patch + shift));
  cv::Mat depth(k.height, k.width, CV_32F, cv::Scalar(3.0));  // the wall, 3 m away
  depth(goal_patch + shift).setTo(0.8);

  auto flow_of = [&](double max_depth, int& used) {
    DenseCorrespondenceVsOptions opt;
    opt.max_depth = max_depth;
    DenseCorrespondenceVs law(default_backbone(), k, goal, opt);
    const CameraVelocityStep out = law.step(current, depth);
    EXPECT_TRUE(out.ok) << out.why;
    used = law.counts().used;
    const cv::Point2d c = (goal_patch + shift).tl() + cv::Point(goal_patch.width / 2, goal_patch.height / 2);
    return Eigen::Vector2d(point_interaction_matrix((c.x - k.cx) / k.fx, (c.y - k.cy) / k.fy, 0.8) *
                           out.camera_velocity);
  };
  const Eigen::Vector2d expected = -0.5 * Eigen::Vector2d(shift.x / k.fx, shift.y / k.fy);
  int used_target = 0, used_all = 0;
  const Eigen::Vector2d target_only = flow_of(2.0, used_target), with_wall = flow_of(4.0, used_all);
  std::printf(
      "target only: %d points, flow %.4f %.4f; with the wall: %d points, flow %.4f %.4f; expected %.4f "
      "%.4f\n",
      used_target, target_only.x(), target_only.y(), used_all, with_wall.x(), with_wall.y(), expected.x(),
      expected.y());
  EXPECT_GT(used_all, 2 * used_target);
  EXPECT_LT((target_only - expected).norm(), 0.25 * expected.norm());
  EXPECT_LT(with_wall.norm(), 0.6 * expected.norm()) << "the static wall should have held the command back";
}

TEST(DenseVs, TooFewCorrespondencesWithoutGeometryIsNotOk) {
  const Intrinsics k;
  const cv::Mat img = texture(k.width, k.height, 9);
  DenseCorrespondenceVs law(default_backbone(), k, img);
  const cv::Mat no_geometry(k.height, k.width, CV_32F, cv::Scalar(0));
  const CameraVelocityStep out = law.step(img, no_geometry);
  EXPECT_FALSE(out.ok);
  EXPECT_NE(out.why.find("valid depth"), std::string::npos) << out.why;
  EXPECT_TRUE(out.camera_velocity.isZero());
  EXPECT_GT(law.counts().similar, 100);  // it matched plenty; depth removed them all
  EXPECT_EQ(law.counts().used, 0);
  // Wrong inputs say what is wrong.
  EXPECT_THROW(law.step(img, cv::Mat(k.height, k.width, CV_16U, cv::Scalar(0))), std::invalid_argument);
  EXPECT_THROW(law.step(cv::Mat(240, 320, CV_8UC3), no_geometry), std::invalid_argument);
  DenseCorrespondenceVsOptions bad;
  bad.min_correspondences = 2;
  EXPECT_THROW(DenseCorrespondenceVs(default_backbone(), k, img, bad), std::invalid_argument);
}

// Camera-only closed loop on the simulator's renderer: the board with its tag in front of the textured
// background plate (depth 0). Each step: render RGB-D, ask the law for a camera twist, and move the TARGET
// by the opposite motion in the camera frame (cam←target ← exp(ξ·dt)⁻¹ · cam←target), which is what the
// eye-to-hand mapping makes the arm do.
TEST(DenseVs, ClosedLoopOnRenderedBoardConverges) {
  SceneConfig cfg;  // default camera, textured background, sensor noise, blur and exposure jitter
  Renderer renderer(cfg);
  const Intrinsics& k = cfg.intrinsics;
  Pose goal_cam_T_target = Pose::Identity();
  goal_cam_T_target.linear() = facing_camera();
  goal_cam_T_target.translation() = Eigen::Vector3d(0.02, -0.01, 0.65);
  auto render = [&](const Pose& cam_T_target, uint64_t seed) {
    SceneState s;
    s.target_pose = renderer.camera_pose() * cam_T_target;
    return renderer.render(s, seed);
  };
  const RenderOutput goal = render(goal_cam_T_target, 1);

  struct Case {
    const char* name;
    DenseCorrespondenceVsOptions opt;
  };
  std::vector<Case> cases(2);
  cases[0].name = "plain (ViT-VS)";
  cases[1].name = "subcell + Huber";
  cases[1].opt.subcell = true;
  cases[1].opt.robust_iterations = 3;
  for (Case& c : cases) {
    DenseCorrespondenceVs law(default_backbone(), k, goal.rgb, c.opt);
    Pose cam_T_target = goal_cam_T_target;
    cam_T_target.translation() += Eigen::Vector3d(0.04, -0.03, 0.06);
    cam_T_target.linear() = Eigen::AngleAxisd(6.0 * M_PI / 180, Eigen::Vector3d(0.3, 1.0, 0.5).normalized()) *
                            cam_T_target.linear();
    auto errors = [&](double& t_err, double& r_err) {
      t_err = (cam_T_target.translation() - goal_cam_T_target.translation()).norm();
      r_err = rotation_angle(goal_cam_T_target.linear().transpose() * cam_T_target.linear());
    };
    double t0, r0, t_err, r_err;
    errors(t0, r0);
    const double dt = 0.2;
    int failures = 0;
    double best_t = t0;
    for (int it = 0; it < 80; ++it) {
      const RenderOutput frame = render(cam_T_target, 100 + uint64_t(it));
      const CameraVelocityStep out = law.step(frame.rgb, frame.depth);
      if (!out.ok) {
        ++failures;
        continue;
      }
      cam_T_target = se3_exp(out.camera_velocity * dt).inverse() * cam_T_target;
      errors(t_err, r_err);
      best_t = std::min(best_t, t_err);
      if (it % 10 == 0)
        std::printf("%s it %2d: %3d points, ‖s−s*‖ %.4f, translation %.1f mm, rotation %.2f°\n", c.name, it,
                    law.counts().used, out.feature_error, 1e3 * t_err, r_err * 180 / M_PI);
    }
    errors(t_err, r_err);
    std::printf(
        "%s: translation %.1f → %.1f mm (best %.1f), rotation %.2f → %.2f°, %d steps without command\n",
        c.name, 1e3 * t0, 1e3 * t_err, 1e3 * best_t, r0 * 180 / M_PI, r_err * 180 / M_PI, failures);
    EXPECT_EQ(failures, 0) << c.name;
    EXPECT_LT(t_err, 0.3 * t0) << c.name;
    EXPECT_LT(r_err, 0.5 * r0) << c.name;
  }
}
