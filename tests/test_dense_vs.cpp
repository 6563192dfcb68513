// The ViT-VS-E2H baseline's image-space law (deploy/baselines/dense_correspondence_vs.h): the point
// interaction matrix against the pinhole projection, mutual-nearest-neighbour correspondences on a known
// image shift, static background removal by depth (synthetic wall, the simulator's background plate),
// and camera-only closed-loop convergence on a textured planar target (the target moved by the opposite
// of the commanded camera twist, as eye-to-hand).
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

// A smooth random texture (CV_8UC3 RGB), width × height px: blurred noise at two scales, so every cell of the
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
      // Cells across the patch outline are distinctive too; their centres may lie half a cell outside.
      const cv::Rect around(goal_patch.x - 10, goal_patch.y - 8, goal_patch.width + 20,
                            goal_patch.height + 16);
      EXPECT_TRUE(around.contains(cv::Point(int(m.goal_px.x), int(m.goal_px.y))));
    }
    std::sort(errors.begin(), errors.end());
    const double median_error = errors[errors.size() / 2];
    std::printf(
        "subcell %d: %zu matches (%d mutual), %.0f%% within a cell of the shift, median error %.1f px\n",
        int(subcell), matches.size(), law.counts().mutual, 100.0 * within_cell / double(matches.size()),
        median_error);
    EXPECT_GE(within_cell, int(0.9 * double(matches.size()))) << "subcell " << subcell;
    // Patch centres are 20×15 px apart: a shift of (23, −17) is (1.15, −1.13) cells, so the nearest cell
    // is off by about (3, 2) px.
    EXPECT_LT(median_error, 6.0);

    // The command moves the camera so the points flow back toward the goal: the predicted image motion of
    // the patch centre is about −λ (s − s*).
    const cv::Point2d centre =
        (goal_patch + shift).tl() + cv::Point(goal_patch.width / 2, goal_patch.height / 2);
    const Eigen::Vector2d flow =
        point_interaction_matrix((centre.x - k.cx) / k.fx, (centre.y - k.cy) / k.fy, 1.0) *
        out.camera_velocity;
    const Eigen::Vector2d expected = -opt.gain * Eigen::Vector2d(shift.x / k.fx, shift.y / k.fy);
    EXPECT_LT((flow - expected).norm(), 0.25 * expected.norm()) << "flow " << flow.transpose();
    double squared = 0;
    for (const DenseCorrespondence& m : matches)
      squared += std::pow((m.current_px.x - m.goal_px.x) / k.fx, 2) +
                 std::pow((m.current_px.y - m.goal_px.y) / k.fy, 2);
    EXPECT_NEAR(out.feature_error, std::sqrt(squared), 1e-9);
  }
}

// Eye-to-hand: a textured wall stays put while the target turns in the image plane. Inside the depth
// window, the wall's correspondences (zero displacement) join the least squares: no twist can turn the
// target about the optical axis and keep the wall still, so they vote against the rotation and the
// command falls short. Bounding the depth window to the working volume, as the law's options do, removes
// the wall. (For a lateral shift parallax lets a translation plus a rotation satisfy both; the command then
// carries a rotation the target does not need.)
TEST(DenseVs, StaticBackgroundIsRemovedByTheDepthWindow) {
  const Intrinsics k;
  const cv::Rect patch(200, 150, 240, 180);  // centred on the principal point
  const double target_depth = 0.8, turn_deg = 8.0;
  const cv::Mat wall = texture(k.width, k.height, 3);
  cv::Mat layer(k.height, k.width, CV_8UC3, cv::Scalar(0, 0, 0)),
      mask(k.height, k.width, CV_8U, cv::Scalar(0));
  texture(patch.width, patch.height, 5).copyTo(layer(patch));
  mask(patch).setTo(255);
  const cv::Mat turn = cv::getRotationMatrix2D(cv::Point2f(float(k.cx), float(k.cy)), turn_deg, 1.0);
  cv::Mat turned_layer, turned_mask;
  cv::warpAffine(layer, turned_layer, turn, layer.size(), cv::INTER_LINEAR);
  cv::warpAffine(mask, turned_mask, turn, mask.size(), cv::INTER_NEAREST);
  cv::Mat goal = wall.clone(), current = wall.clone();
  layer.copyTo(goal, mask);
  turned_layer.copyTo(current, turned_mask);
  cv::Mat depth(k.height, k.width, CV_32F, cv::Scalar(3.0));  // the wall, 3 m away
  depth.setTo(target_depth, turned_mask);

  // How much of the flow that would undo the turn the command produces on the target, as a fraction:
  // (L v)·(−λ e) / ‖λ e‖² summed over the patch corners.
  auto undone_fraction = [&](double max_depth, int& used) {
    DenseCorrespondenceVsOptions opt;
    opt.max_depth = max_depth;
    // A few of the ~50 target matches are wrong, and plain least squares on so few misses the rotation
    // by ±50 %; Huber weights bring it within a few percent.
    opt.robust_iterations = 3;
    DenseCorrespondenceVs law(default_backbone(), k, goal, opt);
    const CameraVelocityStep out = law.step(current, depth);
    EXPECT_TRUE(out.ok) << out.why;
    used = law.counts().used;
    double along = 0, norm2 = 0;
    for (const cv::Point2f corner :
         {cv::Point2f(float(patch.x), float(patch.y)), cv::Point2f(float(patch.br().x), float(patch.y)),
          cv::Point2f(float(patch.br().x), float(patch.br().y)),
          cv::Point2f(float(patch.x), float(patch.br().y))}) {
      const cv::Point2d c(
          turn.at<double>(0, 0) * corner.x + turn.at<double>(0, 1) * corner.y + turn.at<double>(0, 2),
          turn.at<double>(1, 0) * corner.x + turn.at<double>(1, 1) * corner.y + turn.at<double>(1, 2));
      const Eigen::Vector2d wanted =
          -opt.gain * Eigen::Vector2d((c.x - corner.x) / k.fx, (c.y - corner.y) / k.fy);
      const Eigen::Vector2d flow =
          point_interaction_matrix((c.x - k.cx) / k.fx, (c.y - k.cy) / k.fy, target_depth) *
          out.camera_velocity;
      along += flow.dot(wanted);
      norm2 += wanted.squaredNorm();
    }
    return along / norm2;
  };
  int used_target = 0, used_all = 0;
  const double target_only = undone_fraction(2.0, used_target), with_wall = undone_fraction(4.0, used_all);
  std::printf("target only: %d points, %.2f of the needed flow; with the wall: %d points, %.2f\n",
              used_target, target_only, used_all, with_wall);
  EXPECT_GT(used_all, 2 * used_target);
  EXPECT_NEAR(target_only, 1.0, 0.25);
  EXPECT_LT(with_wall, 0.3) << "the static wall should have held the command back";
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
  // The backbone factory's default (the weight-free oriented-gradient backbone) behind the config overload.
  DenseCorrespondenceVs from_config(BackboneConfig{}, k, img);
  EXPECT_EQ(from_config.goal_descriptors().dim, from_config.backbone().dim());
  EXPECT_FALSE(from_config.step(img, no_geometry).ok);
  DenseCorrespondenceVsOptions bad;
  bad.min_correspondences = 2;
  EXPECT_THROW(DenseCorrespondenceVs(default_backbone(), k, img, bad), std::invalid_argument);
}

// The simulator's own frames: the board with its tag in front of the textured background plate, which
// has no geometry (depth 0). Most raw mutual matches lie on the plate (static in eye-to-hand); the depth
// test must leave only points on the target. The renderer's target mask, ground truth, only checks that.
TEST(DenseVs, RenderedBackgroundPlateDropsOutByDepth) {
  SceneConfig cfg;  // default camera, textured background, sensor noise, blur and exposure jitter
  const Renderer renderer(cfg);
  const Intrinsics& k = cfg.intrinsics;
  Pose goal_pose = Pose::Identity(), current_pose = Pose::Identity();
  goal_pose.linear() = facing_camera();
  goal_pose.translation() = Eigen::Vector3d(0.02, -0.01, 0.6);
  current_pose.linear() = Eigen::AngleAxisd(0.05, Eigen::Vector3d::UnitY()) * facing_camera();
  current_pose.translation() = Eigen::Vector3d(0.04, -0.02, 0.63);
  auto render = [&](const Pose& cam_T_target, uint64_t seed) {
    SceneState s;
    s.target_pose = renderer.camera_pose() * cam_T_target;
    return renderer.render(s, seed);
  };
  const RenderOutput goal = render(goal_pose, 1), current = render(current_pose, 2);
  // A point's depth window (the cell around it) must overlap the target.
  auto on_target = [&](const cv::Mat& mask, cv::Point2d px) {
    const cv::Rect window(int(px.x) - 10, int(px.y) - 7, 21, 15);
    return cv::countNonZero(mask(window & cv::Rect(0, 0, mask.cols, mask.rows))) > 0;
  };
  for (const bool with_goal_depth : {false, true}) {
    DenseCorrespondenceVs law(default_backbone(), k, goal.rgb, {}, with_goal_depth ? goal.depth : cv::Mat());
    const CameraVelocityStep out = law.step(current.rgb, current.depth);
    const DenseCorrespondenceCounts& n = law.counts();
    std::printf("goal depth %d: %d mutual, %d similar, %d with depth, %d used\n", int(with_goal_depth),
                n.mutual, n.similar, n.with_depth, n.used);
    ASSERT_TRUE(out.ok) << out.why;
    if (!with_goal_depth) {
      EXPECT_GT(n.mutual, 5 * n.with_depth) << "the plate should dominate the raw matches";
    }
    for (const DenseCorrespondence& m : law.correspondences()) {
      EXPECT_TRUE(on_target(current.target_mask, m.current_px)) << m.current_px;
      if (with_goal_depth) {
        EXPECT_TRUE(on_target(goal.target_mask, m.goal_px)) << m.goal_px;
      }
    }
  }
}

// A camera-only RGB-D rendering of a textured planar target (the board's 0.297 × 0.210 m, printed with a
// smooth random texture): the texture warped by the plane's homography over a static textured background
// plate without geometry (depth 0), depth from the ray–plane intersection, Gaussian sensor noise. The
// simulator's board is plain apart from its 6.6 cm tag: with the weight-free backbone most of its ~50
// mutual matches pair plain cells at random, and the same loop on rendered frames diverges from the first
// step (even from 2.7 cm / 3° at 0.5 m, plain or with sub-cell points and Tukey weights). A textured
// target is what ViT-VS's dense matching needs.
struct TexturedPlaneScene {
  Intrinsics k;
  double width = 0.297, height = 0.210, noise_sigma = 2.0;
  cv::Mat texture = ::texture(320, 226, 21), background = ::texture(640, 480, 22);
  cv::Mat opaque = cv::Mat(226, 320, CV_8U, cv::Scalar(255));
  mutable cv::Mat mask, noise, work;

  void render(const Pose& cam_T_target, uint64_t seed, cv::Mat& rgb, cv::Mat& depth) const {
    // Texture pixel (i, j) ↦ target point ((i + ½)·w/W − w/2, h/2 − (j + ½)·h/H, 0) ↦ image via K [r1 r2 t].
    Eigen::Matrix3d A;
    A << width / texture.cols, 0, -width / 2 + 0.5 * width / texture.cols, 0, -height / texture.rows,
        height / 2 - 0.5 * height / texture.rows, 0, 0, 1;
    Eigen::Matrix3d K;
    K << k.fx, 0, k.cx, 0, k.fy, k.cy, 0, 0, 1;
    Eigen::Matrix3d P;
    P << cam_T_target.linear().col(0), cam_T_target.linear().col(1), cam_T_target.translation();
    const Eigen::Matrix3d H = K * P * A;
    cv::Mat Hcv(3, 3, CV_64F);
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) Hcv.at<double>(r, c) = H(r, c);
    background.copyTo(rgb);
    cv::warpPerspective(texture, rgb, Hcv, rgb.size(), cv::INTER_LINEAR, cv::BORDER_TRANSPARENT);
    cv::warpPerspective(opaque, mask, Hcv, rgb.size(), cv::INTER_NEAREST, cv::BORDER_CONSTANT, 0);
    depth.create(k.height, k.width, CV_32F);
    const Eigen::Vector3d n = cam_T_target.linear().col(2);
    const double n_dot_t = n.dot(cam_T_target.translation());
    for (int v = 0; v < k.height; ++v)
      for (int u = 0; u < k.width; ++u) {
        const Eigen::Vector3d ray((u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0);
        depth.at<float>(v, u) = mask.at<uint8_t>(v, u) ? float(n_dot_t / n.dot(ray)) : 0.f;
      }
    noise.create(rgb.size(), CV_32FC3);
    cv::RNG(seed).fill(noise, cv::RNG::NORMAL, 0, noise_sigma);
    rgb.convertTo(work, CV_32FC3);
    work += noise;
    work.convertTo(rgb, CV_8UC3);
  }
};

// Camera-only closed loop, eye-to-hand style: each step renders RGB-D, asks the law for a camera twist ξ,
// and moves the TARGET by the opposite motion in the camera frame, cam←target ← exp(ξ·dt)⁻¹ · cam←target,
// which is what the eye-to-hand mapping makes the arm do.
TEST(DenseVs, ClosedLoopOnTexturedPlaneConverges) {
  const TexturedPlaneScene scene;
  Pose goal_cam_T_target = Pose::Identity();
  goal_cam_T_target.linear() = facing_camera();
  goal_cam_T_target.translation() = Eigen::Vector3d(0.02, -0.01, 0.65);
  cv::Mat goal_rgb, goal_depth, rgb, depth;
  scene.render(goal_cam_T_target, 1, goal_rgb, goal_depth);

  struct Case {
    const char* name;
    DenseCorrespondenceVsOptions opt;
  };
  // The ViT-VS defaults (patch centres, plain least squares) stall at ~20 mm here while the rotation grows
  // (8° → 20°): a quarter of the ~40 matches are wrong and the half-cell quantization of s hides the
  // last centimetres. Sub-cell points and robust weights are what converges.
  using Robust = DenseCorrespondenceVsOptions::RobustWeight;
  std::vector<Case> cases(2);
  cases[0].name = "subcell + Tukey";
  cases[0].opt.robust_weight = Robust::kTukey;
  cases[1].name = "subcell + Huber";
  cases[1].opt.robust_weight = Robust::kHuber;
  for (Case& c : cases) {
    c.opt.subcell = true;
    c.opt.robust_iterations = 3;
  }
  for (Case& c : cases) {
    DenseCorrespondenceVs law(default_backbone(), scene.k, goal_rgb, c.opt);
    Pose cam_T_target = goal_cam_T_target;
    cam_T_target.translation() += Eigen::Vector3d(0.04, -0.03, 0.06);
    cam_T_target.linear() = Eigen::AngleAxisd(8.0 * M_PI / 180, Eigen::Vector3d(0.3, 1.0, 0.5).normalized()) *
                            cam_T_target.linear();
    auto errors = [&](double& t_err, double& r_err) {
      t_err = (cam_T_target.translation() - goal_cam_T_target.translation()).norm();
      r_err = rotation_angle(goal_cam_T_target.linear().transpose() * cam_T_target.linear());
    };
    double t0, r0, t_err, r_err;
    errors(t0, r0);
    const double dt = 0.2;
    int failures = 0;
    double first_feature_error = 0, last_feature_error = 0;
    for (int it = 0; it < 100; ++it) {
      scene.render(cam_T_target, 100 + uint64_t(it), rgb, depth);
      const CameraVelocityStep out = law.step(rgb, depth);
      if (!out.ok) {
        ++failures;
        continue;
      }
      if (it == 0) first_feature_error = out.feature_error / std::sqrt(double(law.counts().used));
      last_feature_error = out.feature_error / std::sqrt(double(law.counts().used));
      cam_T_target = se3_exp(out.camera_velocity * dt).inverse() * cam_T_target;
      if (it % 20 == 0) {
        errors(t_err, r_err);
        std::printf("%s it %2d: %3d points, translation %.1f mm, rotation %.2f°\n", c.name, it,
                    law.counts().used, 1e3 * t_err, r_err * 180 / M_PI);
      }
    }
    errors(t_err, r_err);
    std::printf(
        "%s: translation %.1f → %.1f mm, rotation %.2f → %.2f°, RMS point error %.1f → %.1f px, %d steps "
        "without command\n",
        c.name, 1e3 * t0, 1e3 * t_err, r0 * 180 / M_PI, r_err * 180 / M_PI, first_feature_error * scene.k.fx,
        last_feature_error * scene.k.fx, failures);
    EXPECT_EQ(failures, 0) << c.name;
    EXPECT_LT(t_err, 0.3 * t0) << c.name;
    EXPECT_LT(r_err, 0.5 * r0) << c.name;
  }
}
