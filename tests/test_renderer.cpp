// The simulated rig's renderer and the evaluator's tag detector: detection accuracy on rendered frames,
// depth / mask ground truth, occlusion, determinism, scene variants and strict config parsing.
#include <gtest/gtest.h>
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <string>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "core/rng.h"
#include "deploy/sim/renderer.h"
#include "deploy/tag_detector.h"

using namespace wm;
using namespace wm::deploy;

namespace {

SceneConfig parse(const std::string& json) {
  ConfigReader r = ConfigReader::from_string(json, "test.json");
  return parse_scene_config(r);
}

// cam←board with the board facing the camera upright, then tilted by `tilt` about an in-plane axis at
// angle `axis_angle` and rotated in-plane by `roll`.
Eigen::Matrix3d board_rotation(double roll, double tilt, double axis_angle) {
  Eigen::Matrix3d facing;
  facing << 1, 0, 0, 0, -1, 0, 0, 0, -1;
  Eigen::Vector3d axis(std::cos(axis_angle), std::sin(axis_angle), 0);
  return facing * Eigen::AngleAxisd(tilt, axis).toRotationMatrix() *
         Eigen::AngleAxisd(roll, Eigen::Vector3d::UnitZ()).toRotationMatrix();
}

SceneState state_at(const Renderer& r, const Eigen::Vector3d& c_cam, const Eigen::Matrix3d& R_cam) {
  Pose cam_T_board = Pose::Identity();
  cam_T_board.linear() = R_cam;
  cam_T_board.translation() = c_cam;
  SceneState s;
  s.target_pose = r.camera_pose() * cam_T_board;
  // Dummy arm links behind the board (farther from the camera), so they never occlude the tag.
  auto base = [&](const Eigen::Vector3d& p) { return r.camera_pose() * p; };
  s.links.push_back({base(c_cam + Eigen::Vector3d(0.05, 0.05, 0.35)),
                     base(c_cam + Eigen::Vector3d(0.25, 0.3, 0.5)), 0.045,
                     Eigen::Vector3f(0.75f, 0.75f, 0.78f)});
  s.links.push_back({base(c_cam + Eigen::Vector3d(0.25, 0.3, 0.5)),
                     base(c_cam + Eigen::Vector3d(0.1, 0.6, 0.8)), 0.05, Eigen::Vector3f(0.3f, 0.3f, 0.32f)});
  return s;
}

double median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v.empty() ? NAN : v[v.size() / 2];
}

}  // namespace

TEST(Renderer, TagDetectionAccuracyOverRandomPoses) {
  SceneConfig cfg = parse("{}");  // default noise, blur, textured background
  Renderer renderer(cfg);
  TagDetector detector(cfg.intrinsics, cfg.tag_size);
  Rng rng(2024);
  int in_view = 0, detected = 0;
  std::vector<double> errors;
  double max_err = 0, bias_x = 0, bias_y = 0;
  for (int i = 0; i < 150; ++i) {
    double z = rng.uniform(0.6, 1.6);
    Eigen::Vector3d c(rng.uniform(-0.35, 0.35) * z, rng.uniform(-0.25, 0.25) * z, z);
    Eigen::Matrix3d R =
        board_rotation(rng.uniform(0, 2 * M_PI), rng.uniform(0, 50 * M_PI / 180), rng.uniform(0, 2 * M_PI));
    SceneState s = state_at(renderer, c, R);
    RenderOutput out = renderer.render(s, 1000 + i);
    if (!out.tag_in_view) continue;
    ++in_view;
    auto det = detector.detect(out.rgb);
    if (!det) {
      double side = 1e9;
      for (int k = 0; k < 4; ++k) {
        const auto &p = out.tag_corners[k], &q = out.tag_corners[(k + 1) % 4];
        side = std::min(side, std::hypot(p.x - q.x, p.y - q.y));
      }
      std::printf("missed pose %d: distance %.2f m, shortest tag side %.1f px\n", i, z, side);
      if (std::getenv("WMVS_DUMP_MISSES")) cv::imwrite("/tmp/miss_" + std::to_string(i) + ".png", out.rgb);
      continue;
    }
    ++detected;
    for (int k = 0; k < 4; ++k) {
      double e =
          std::hypot(det->corners[k].x - out.tag_corners[k].x, det->corners[k].y - out.tag_corners[k].y);
      errors.push_back(e);
      bias_x += det->corners[k].x - out.tag_corners[k].x, bias_y += det->corners[k].y - out.tag_corners[k].y;
      max_err = std::max(max_err, e);
    }
    // The PnP pose agrees with the ground truth board pose.
    Pose truth = renderer.camera_pose().inverse() * s.target_pose;
    EXPECT_LT((det->camera_T_tag.translation() - truth.translation()).norm(), 0.03 * z) << "pose " << i;
  }
  double rate = double(detected) / std::max(in_view, 1);
  std::printf("tag in view %d, detected %d (rate %.2f %%), median corner error %.3f px, max %.3f px\n",
              in_view, detected, 100 * rate, median(errors), max_err);
  // A pixel-convention mistake would show as a common shift of all corners.
  bias_x /= std::max<size_t>(errors.size(), 1), bias_y /= std::max<size_t>(errors.size(), 1);
  std::printf("mean corner offset (%.3f, %.3f) px\n", bias_x, bias_y);
  EXPECT_LT(std::hypot(bias_x, bias_y), 0.1);
  ASSERT_GE(in_view, 100);
  EXPECT_GE(rate, 0.99);
  EXPECT_LE(median(errors), 0.5);
}

TEST(Renderer, DepthAndMaskGroundTruth) {
  SceneConfig cfg = parse(R"({"sensor": {"noise_sigma": 0, "blur_sigma": 0}})");
  Renderer renderer(cfg);
  Eigen::Vector3d c(0, 0, 1.0);  // projects exactly onto the pixel centre (cx, cy)
  SceneState s = state_at(renderer, c, board_rotation(0.3, 0.5, 1.0));
  RenderOutput out = renderer.render(s, 1);
  EXPECT_NEAR(out.depth.at<float>(240, 320), 1.0, 1e-3);
  EXPECT_EQ(out.target_mask.at<uint8_t>(240, 320), 255);
  // Fronto-parallel: the mask is the projected rectangle.
  s = state_at(renderer, c, board_rotation(0, 0, 0));
  out = renderer.render(s, 1);
  const double hw = 0.297 / 2 * cfg.intrinsics.fx, hh = 0.210 / 2 * cfg.intrinsics.fy;
  EXPECT_NEAR(cv::countNonZero(out.target_mask), 4 * hw * hh, 0.02 * 4 * hw * hh);
  EXPECT_EQ(out.target_mask.at<uint8_t>(240 + int(0.9 * hh), 320 + int(0.9 * hw)), 255);
  EXPECT_EQ(out.target_mask.at<uint8_t>(240 + int(1.1 * hh), 320), 0);
  EXPECT_EQ(out.target_mask.at<uint8_t>(5, 5), 0);
  EXPECT_EQ(out.depth.at<float>(5, 5), 0.0f);
  EXPECT_NEAR(out.depth.at<float>(240 + int(0.9 * hh), 320 + int(0.9 * hw)), 1.0, 1e-4);
}

TEST(Renderer, CapsuleOccludesTag) {
  SceneConfig cfg = parse("{}");
  Renderer renderer(cfg);
  TagDetector detector(cfg.intrinsics, cfg.tag_size);
  Eigen::Vector3d c(0, 0, 0.9);
  SceneState s = state_at(renderer, c, board_rotation(0.2, 0.2, 0.5));
  RenderOutput free = renderer.render(s, 3);
  ASSERT_TRUE(free.tag_in_view);
  ASSERT_TRUE(detector.detect(free.rgb).has_value());
  s.links.push_back({renderer.camera_pose() * Eigen::Vector3d(-0.15, 0, 0.7),
                     renderer.camera_pose() * Eigen::Vector3d(0.15, 0, 0.7), 0.035,
                     Eigen::Vector3f(0.5f, 0.5f, 0.5f)});
  RenderOutput occ = renderer.render(s, 3);
  EXPECT_EQ(occ.target_mask.at<uint8_t>(240, 320), 0);
  EXPECT_NEAR(occ.depth.at<float>(240, 320), 0.7 - 0.035, 2e-3);
  EXPECT_LT(cv::countNonZero(occ.target_mask), cv::countNonZero(free.target_mask));
  EXPECT_FALSE(detector.detect(occ.rgb).has_value());
}

TEST(Renderer, Deterministic) {
  SceneConfig cfg = parse(R"({"distractor": {"enabled": true}})");
  Renderer renderer(cfg);
  SceneState s = state_at(renderer, Eigen::Vector3d(0.1, 0.05, 1.1), board_rotation(1.0, 0.4, 2.0));
  s.time = 0.7;
  const int threads = omp_get_max_threads();
  omp_set_num_threads(1);
  RenderOutput a = renderer.render(s, 42);
  omp_set_num_threads(std::max(threads, 2));
  RenderOutput b = renderer.render(s, 42), c = renderer.render(s, 43);
  omp_set_num_threads(threads);
  EXPECT_EQ(cv::norm(a.rgb, b.rgb, cv::NORM_INF), 0);
  EXPECT_EQ(cv::norm(a.depth, b.depth, cv::NORM_INF), 0);
  EXPECT_EQ(cv::norm(a.target_mask, b.target_mask, cv::NORM_INF), 0);
  EXPECT_GT(cv::norm(a.rgb, c.rgb, cv::NORM_L1), 0);
  EXPECT_EQ(cv::norm(a.depth, c.depth, cv::NORM_INF), 0);  // noise only touches the colour
}

TEST(Renderer, DarkBackgroundIsDarker) {
  SceneState s;
  s.target_pose.translation() = Eigen::Vector3d(0.45, 0, 0.45);
  Renderer textured(parse("{}")), dark(parse(R"({"background": {"type": "dark"}})"));
  s.target_pose.linear() = textured.camera_pose().linear() * board_rotation(0, 0, 0);
  double mt = cv::mean(textured.render(s, 1).rgb)[0], md = cv::mean(dark.render(s, 1).rgb)[0];
  std::printf("mean red: textured %.1f, dark %.1f\n", mt, md);
  EXPECT_LT(md, 0.5 * mt);
}

TEST(Renderer, DistractorMoves) {
  Renderer r(parse(R"({"distractor": {"enabled": true}, "sensor": {"noise_sigma": 0},
                       "lighting": {"exposure_jitter": 0}})"));
  SceneState s = state_at(r, Eigen::Vector3d(0, 0.2, 1.0), board_rotation(0, 0, 0));
  s.links.clear();
  RenderOutput a = r.render(s, 1);
  s.time = 1.0;
  RenderOutput b = r.render(s, 1);
  cv::Mat diff;
  cv::absdiff(a.rgb, b.rgb, diff);
  cv::cvtColor(diff, diff, cv::COLOR_RGB2GRAY);
  EXPECT_GT(cv::countNonZero(diff > 20), 500);
  EXPECT_EQ(cv::norm(a.target_mask, b.target_mask, cv::NORM_INF), 0);
}

TEST(Renderer, ZeroShotTargets) {
  for (const char* type : {"hemisphere", "capsule"}) {
    Renderer r(parse(std::string(R"({"target": {"type": ")") + type + "\"}}"));
    SceneState s = state_at(r, Eigen::Vector3d(0, 0, 0.8), board_rotation(0.3, 0.6, 0.2));
    RenderOutput out = r.render(s, 5);
    int n = cv::countNonZero(out.target_mask);
    EXPECT_GT(n, 200) << type;
    EXPECT_FALSE(out.tag_in_view) << type;
    EXPECT_GT(out.depth.at<float>(240, 320), 0.7f) << type;
    EXPECT_LT(out.depth.at<float>(240, 320), 0.8f) << type;
  }
}

TEST(SceneConfig, RefusesBadKeys) {
  auto expect_error = [](const std::string& json, const std::string& key) {
    try {
      parse(json);
      ADD_FAILURE() << "accepted " << json;
    } catch (const ConfigError& e) {
      EXPECT_NE(std::string(e.what()).find("'" + key + "'"), std::string::npos) << e.what();
    }
  };
  expect_error(R"({"camera": {"fxx": 500}})", "camera.fxx");
  expect_error(R"({"camera": {"fx": "big"}})", "camera.fx");
  expect_error(R"({"camera": {"fx": -516.6}})", "camera.fx");
  expect_error(R"({"camera": {"width": 0}})", "camera.width");
  expect_error(R"({"sensor": {"noise_sigma": -1}})", "sensor.noise_sigma");
  expect_error(R"({"target": {"type": "cube"}})", "target.type");
  expect_error(R"({"lighting": {"direction": [0, 0]}})", "lighting.direction");
  expect_error(R"({"sceen": {}})", "sceen");
  SceneConfig ok =
      parse(R"({"camera": {"fx": 600, "position": [2, 0, 0.6]}, "distractor": {"enabled": true}})");
  EXPECT_EQ(ok.intrinsics.fx, 600);
  EXPECT_TRUE(ok.distractor_enabled);
}
