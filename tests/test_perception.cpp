// Perception building blocks: the weight-free backbone, matching and RANSAC similarity on synthetic
// motions with known answers, the servo coordinate, the channel map and the ROI segmenter.
#include <gtest/gtest.h>

#include <cmath>
#include <random>

#include <opencv2/imgproc.hpp>

#include "deploy/perception/channel_map.h"
#include "deploy/perception/oriented_gradient_backbone.h"
#include "deploy/perception/segmenter.h"
#include "deploy/perception/servo_coordinate.h"
#include "deploy/perception/target_tracker.h"

using namespace wm;
using namespace wm::deploy;

namespace {

// A 640×480 RGB scene of random coloured rectangles and ellipses: texture everywhere, no symmetry.
cv::Mat random_scene(uint32_t seed) {
  std::mt19937 rng(seed);
  cv::Mat img(480, 640, CV_8UC3, cv::Scalar(90, 120, 100));
  std::uniform_int_distribution<int> x(0, 640), y(0, 480), size(8, 60), c(0, 255);
  for (int i = 0; i < 400; ++i) {
    const cv::Scalar col(c(rng), c(rng), c(rng));
    if (i % 2)
      cv::rectangle(img, cv::Rect(x(rng), y(rng), size(rng), size(rng)), col, cv::FILLED);
    else
      cv::ellipse(img, cv::Point(x(rng), y(rng)), cv::Size(size(rng) / 2, size(rng) / 3), double(c(rng)), 0,
                  360, col, cv::FILLED);
  }
  cv::GaussianBlur(img, img, cv::Size(0, 0), 0.8);
  return img;
}

// goal → current similarity: rotation `deg` and scale `s` about `c`, then a shift.
cv::Matx23d similarity_about(cv::Point2d c, double deg, double s, cv::Point2d shift) {
  const double r = deg * M_PI / 180, a = s * std::cos(r), b = s * std::sin(r);
  return {a, -b, c.x - a * c.x + b * c.y + shift.x, b, a, c.y - b * c.x - a * c.y + shift.y};
}

cv::Mat warp(const cv::Mat& img, const cv::Matx23d& goal_to_current) {
  cv::Mat out;
  cv::warpAffine(img, out, cv::Mat(goal_to_current), img.size(), cv::INTER_LINEAR, cv::BORDER_REFLECT);
  return out;
}

std::vector<uint8_t> box_region(int x0, int y0, int x1, int y1) {
  std::vector<uint8_t> r(size_t(kCells), 0);
  for (int y = y0; y < y1; ++y)
    for (int x = x0; x < x1; ++x) r[size_t(y * kGrid + x)] = 1;
  return r;
}

}  // namespace

TEST(ServoCoordinate, FitSimilarityRecoversAnExactTransform) {
  const cv::Matx23d A = similarity_about({300, 200}, 27.0, 1.3, {15, -40});
  std::vector<cv::Point2d> from{{10, 20}, {400, 50}, {250, 300}, {90, 410}, {600, 470}}, to;
  for (auto p : from)
    to.emplace_back(A(0, 0) * p.x + A(0, 1) * p.y + A(0, 2), A(1, 0) * p.x + A(1, 1) * p.y + A(1, 2));
  const cv::Matx23d B = fit_similarity(from, to);
  for (int i = 0; i < 6; ++i) EXPECT_NEAR(B.val[i], A.val[i], 1e-9);
  EXPECT_THROW(fit_similarity({{1, 1}}, {{2, 2}}), std::invalid_argument);
  EXPECT_THROW(fit_similarity({{1, 1}, {1, 1}}, {{2, 2}, {3, 3}}), std::invalid_argument);
}

TEST(ServoCoordinate, VectorIsCurrentMinusGoalInNormalizedUnits) {
  Intrinsics k;
  // Pure shift of +51.66 px in u, −25.84 px in v: Δx = +0.1, Δy = −0.05, no scale or rotation.
  const cv::Matx23d shift(1, 0, 0.1 * k.fx, 0, 1, -0.05 * k.fy);
  ServoVector e = servo_vector(shift, {320, 240}, k);
  EXPECT_NEAR(e[0], 0.1, 1e-12);
  EXPECT_NEAR(e[1], -0.05, 1e-12);
  EXPECT_NEAR(e[2], 0.0, 1e-12);
  EXPECT_NEAR(e[3], 0.0, 1e-12);
  // Rotation and scale about the reference point move it nowhere.
  e = servo_vector(similarity_about({100, 50}, 170.0, 0.5, {0, 0}), {100, 50}, k);
  EXPECT_NEAR(e[0], 0.0, 1e-12);
  EXPECT_NEAR(e[2], std::log(0.5), 1e-12);
  EXPECT_NEAR(e[3], 170.0 * M_PI / 180, 1e-12);
  // Wrapped: 190° is −170°.
  e = servo_vector(similarity_about({0, 0}, 190.0, 1.0, {0, 0}), {0, 0}, k);
  EXPECT_NEAR(e[3], -170.0 * M_PI / 180, 1e-12);
  EXPECT_NEAR(servo_distance({0.2, 0.0, 0.0, 0.0}, {0.1, 1, 1, 1}), 1.0, 1e-12);  // sqrt(4/4)
}

TEST(OrientedGradients, DescriptorsAreUnitLengthAndDeterministic) {
  OrientedGradientBackbone bb;
  const cv::Mat img = random_scene(1);
  DescriptorGrid a, b;
  cv::Mat scratch;
  describe_frame(bb, img, a, scratch);
  describe_frame(bb, img, b, scratch);
  ASSERT_EQ(a.dim, 128);
  ASSERT_EQ(a.data.size(), size_t(kCells) * 128);
  EXPECT_EQ(a.data, b.data);
  for (int c = 0; c < kCells; ++c) {
    double n = 0;
    for (int d = 0; d < a.dim; ++d) n += double(a.cell(c)[d]) * a.cell(c)[d];
    EXPECT_NEAR(n, 1.0, 1e-4) << "cell " << c;
  }
  EXPECT_THROW(describe_frame(bb, cv::Mat(10, 10, CV_8UC3), a, scratch), std::invalid_argument);
  EXPECT_THROW(describe_frame(bb, cv::Mat(480, 640, CV_8UC1), a, scratch), std::invalid_argument);
}

TEST(OrientedGradients, RotatingTheImageKeepsTheDescriptor) {
  // Rotating about a cell centre by 35°: the descriptor there must stay closer to its old self than to
  // any other cell's (rotation normalization), and nearly equal.
  OrientedGradientBackbone bb;
  const cv::Mat img = random_scene(2);
  DescriptorGrid a, b;
  cv::Mat scratch;
  describe_frame(bb, img, a, scratch);
  const int cell = 15 * kGrid + 16;
  const cv::Point2d c = a.centre(cell);
  describe_frame(bb, warp(img, similarity_about(c, 35.0, 1.0, {0, 0})), b, scratch);
  auto dot = [&](int i) {
    double s = 0;
    for (int d = 0; d < a.dim; ++d) s += double(a.cell(cell)[d]) * b.cell(i)[d];
    return s;
  };
  EXPECT_GT(dot(cell), 0.85);
  int better = 0;
  for (int i = 0; i < kCells; ++i)
    if (i != cell && dot(i) > dot(cell)) ++better;
  EXPECT_EQ(better, 0);
}

TEST(OrientedGradients, OrientationPartTurnsWithTheImageAndKeepsTheHistogram) {
  // With orientation_weight w: 130-D, unit length, the first 128 entries are √(1 − w²) times the
  // rotation-invariant descriptor, and the last two, w·(cos φ, sin φ), turn by the image rotation.
  OrientedGradientOptions o;
  o.orientation_weight = 0.3;
  OrientedGradientBackbone plain, oriented(o);
  EXPECT_NE(plain.identity(), oriented.identity());
  const cv::Mat img = random_scene(2);
  DescriptorGrid a, p, b;
  cv::Mat scratch;
  describe_frame(oriented, img, a, scratch);
  describe_frame(plain, img, p, scratch);
  ASSERT_EQ(a.dim, 130);
  const double keep = std::sqrt(1 - 0.09);
  for (int c = 0; c < kCells; c += 37) {
    double n = 0;
    for (int d = 0; d < a.dim; ++d) n += double(a.cell(c)[d]) * a.cell(c)[d];
    EXPECT_NEAR(n, 1.0, 1e-4) << "cell " << c;
    for (int d = 0; d < 128; ++d) ASSERT_NEAR(a.cell(c)[d], keep * p.cell(c)[d], 1e-6);
  }
  const int cell = 15 * kGrid + 16;
  describe_frame(oriented, warp(img, similarity_about(a.centre(cell), 35.0, 1.0, {0, 0})), b, scratch);
  const double before = std::atan2(a.cell(cell)[129], a.cell(cell)[128]);
  const double after = std::atan2(b.cell(cell)[129], b.cell(cell)[128]);
  // Image y points down: a counter-clockwise rotation on screen is −35° in these angles, or +35°
  // depending on the warp's convention; the magnitude is what matters.
  EXPECT_NEAR(std::abs(std::remainder(after - before, 2 * M_PI)), 35.0 * M_PI / 180, 6.0 * M_PI / 180);
  EXPECT_THROW(OrientedGradientBackbone(OrientedGradientOptions{10, 12, 16, 0.2, 1.0}),
               std::invalid_argument);

  // Harmonics 1 and 4: 132-D, the 4th-harmonic pair turns by 4 × 35° (mod 360°).
  o.orientation_harmonics = {1, 4};
  OrientedGradientBackbone harmonic(o);
  DescriptorGrid h0, h1;
  describe_frame(harmonic, img, h0, scratch);
  describe_frame(harmonic, warp(img, similarity_about(a.centre(cell), 35.0, 1.0, {0, 0})), h1, scratch);
  ASSERT_EQ(h0.dim, 132);
  const double k1 = std::atan2(h0.cell(cell)[129], h0.cell(cell)[128]);
  EXPECT_NEAR(k1, before, 1e-5);
  const double turn4 = std::remainder(
      std::atan2(h1.cell(cell)[131], h1.cell(cell)[130]) - std::atan2(h0.cell(cell)[131], h0.cell(cell)[130]),
      2 * M_PI);
  EXPECT_NEAR(std::abs(std::remainder(turn4 - 4 * (after - before), 2 * M_PI)), 0.0, 1e-3);
  o.orientation_harmonics = {};
  EXPECT_THROW(OrientedGradientBackbone{o}, std::invalid_argument);
}

TEST(Matching, RecoversAKnownSimilarity) {
  OrientedGradientBackbone bb;
  const cv::Mat goal = random_scene(3);
  const cv::Matx23d truth = similarity_about({320, 240}, 12.0, 1.08, {22, -15});
  DescriptorGrid g, c;
  cv::Mat scratch;
  describe_frame(bb, goal, g, scratch);
  describe_frame(bb, warp(goal, truth), c, scratch);
  const std::vector<Match> m =
      mutual_matches(g, box_region(8, 8, 24, 24), c, std::vector<uint8_t>(size_t(kCells), 1), MatchOptions{});
  ASSERT_GE(m.size(), 20u);
  const SimilarityEstimate est = estimate_similarity(m, c.cell_width(), SimilarityOptions{});
  ASSERT_TRUE(est.valid) << est.inliers << " of " << est.matches;
  Intrinsics k;
  const ServoVector want = servo_vector(truth, {320, 240}, k),
                    got = servo_vector(est.goal_to_current, {320, 240}, k);
  EXPECT_NEAR(got[0], want[0], 0.01);
  EXPECT_NEAR(got[1], want[1], 0.01);
  EXPECT_NEAR(got[2], want[2], 0.03);
  EXPECT_NEAR(got[3], want[3], 2.0 * M_PI / 180);
  // Bad regions are refused with the size named.
  EXPECT_THROW(mutual_matches(g, std::vector<uint8_t>(10, 1), c, std::vector<uint8_t>(size_t(kCells), 1),
                              MatchOptions{}),
               std::invalid_argument);
}

TEST(Tracker, FollowsAMovingTargetAndRefinesBelowACell) {
  // A textured patch (the "target") moves over a fixed textured background by known similarities; the
  // goal mask covers the patch in the goal image.
  OrientedGradientBackbone bb;
  Intrinsics k;
  TargetTracker tracker(bb, k);
  const cv::Mat background = random_scene(4), patch_texture = random_scene(5);
  const cv::Point2d centre(320, 240);
  cv::Mat goal_mask(480, 640, CV_8U, cv::Scalar(0));
  cv::rectangle(goal_mask, cv::Rect(220, 160, 200, 160), cv::Scalar(255), cv::FILLED);
  auto render = [&](const cv::Matx23d& goal_to_current, cv::Mat* mask) {
    cv::Mat tex = warp(patch_texture, goal_to_current), m;
    cv::warpAffine(goal_mask, m, cv::Mat(goal_to_current), goal_mask.size(), cv::INTER_NEAREST);
    cv::Mat img = background.clone();
    tex.copyTo(img, m);
    if (mask) *mask = m;
    return img;
  };
  tracker.set_goal(render(cv::Matx23d(1, 0, 0, 0, 1, 0), nullptr), goal_mask);
  double worst_xy = 0, worst_theta = 0;
  for (int t = 0; t <= 10; ++t) {
    const double f = 1.0 - t / 10.0;  // from far to the goal
    const cv::Matx23d truth = similarity_about(centre, 25.0 * f, 1.0 + 0.2 * f, {-90 * f, 40 * f});
    cv::Mat true_mask;
    const cv::Mat frame = render(truth, &true_mask);
    const TrackResult& r = t == 0 ? tracker.associate(frame) : tracker.track(frame);
    ASSERT_TRUE(r.reliable) << "frame " << t;
    const ServoVector want = servo_vector(truth, tracker.goal_reference(), k);
    worst_xy = std::max({worst_xy, std::abs(r.e[0] - want[0]), std::abs(r.e[1] - want[1])});
    worst_theta = std::max(worst_theta, std::abs(r.e[3] - want[3]));
    EXPECT_NEAR(r.e[2], want[2], 0.02) << "frame " << t;
    const double inter = cv::countNonZero(r.mask & true_mask), uni = cv::countNonZero(r.mask | true_mask);
    EXPECT_GT(inter / uni, 0.9) << "frame " << t;
  }
  EXPECT_LT(worst_xy, 0.002);  // 1 px: a twentieth of a grid cell, thanks to the photometric refinement
  EXPECT_LT(worst_theta, 0.2 * M_PI / 180);
  // A frame of a different size is refused.
  EXPECT_THROW(tracker.track(cv::Mat(240, 320, CV_8UC3, cv::Scalar(0))), std::invalid_argument);
}

TEST(ChannelMap, PrincipalComponentsOfKnownData) {
  // 3 strong directions in 40-D plus small isotropic noise: the first three components span them,
  // rows are orthonormal, and the fit is deterministic.
  const int D = 40, n = 2000;
  std::mt19937 rng(7);
  std::normal_distribution<float> N(0, 1);
  std::vector<float> x(size_t(n) * D);
  for (int i = 0; i < n; ++i) {
    const float a = 5 * N(rng), b = 3 * N(rng), c = 2 * N(rng);
    for (int d = 0; d < D; ++d) x[size_t(i) * D + d] = 0.05f * N(rng) + 1.0f;
    x[size_t(i) * D + 0] += a;
    x[size_t(i) * D + 7] += b;
    x[size_t(i) * D + 19] += c;
  }
  const ChannelMap m = fit_channel_map(x, n, D), m2 = fit_channel_map(x, n, D);
  EXPECT_EQ(m.components, m2.components);
  EXPECT_NEAR(std::abs(m.components[0 * D + 0]), 1.0, 3e-3);
  EXPECT_NEAR(std::abs(m.components[1 * D + 7]), 1.0, 3e-3);
  EXPECT_NEAR(std::abs(m.components[2 * D + 19]), 1.0, 3e-3);
  EXPECT_NEAR(m.variance[0], 25.0, 2.0);
  for (int a = 0; a < kAdapterChannels; ++a)
    for (int b = 0; b < kAdapterChannels; ++b) {
      double dot = 0;
      for (int d = 0; d < D; ++d)
        dot += double(m.components[size_t(a) * D + d]) * m.components[size_t(b) * D + d];
      EXPECT_NEAR(dot, a == b ? 1.0 : 0.0, 1e-4);
    }
  EXPECT_THROW(fit_channel_map(x, n, 16), std::invalid_argument);  // fewer dims than channels
  // Adapter input: channel-major, the mask last.
  DescriptorGrid grid;
  grid.dim = D;
  grid.frame_width = 640, grid.frame_height = 480;
  grid.data.clear();
  for (int c = 0; c < kCells; ++c)
    grid.data.insert(grid.data.end(), m.mean.begin(), m.mean.end());  // → components 0
  std::vector<float> mask(size_t(kCells), 0.25f), out(size_t(kAdapterInputChannels) * kCells);
  m.adapter_input(grid, mask, out.data());
  EXPECT_NEAR(out[5], 0.0f, 1e-5f);
  EXPECT_EQ(out[size_t(kAdapterChannels) * kCells + 17], 0.25f);
  grid.dim = D + 1;
  EXPECT_THROW(m.adapter_input(grid, mask, out.data()), std::invalid_argument);
}

TEST(Segmenter, RoiGrabCutFindsTheObjectInTheBox) {
  cv::Mat img = random_scene(8);
  cv::Mat truth(img.size(), CV_8U, cv::Scalar(0));
  const std::vector<cv::Point> quad{{200, 150}, {430, 120}, {460, 330}, {230, 360}};
  cv::fillConvexPoly(truth, quad, cv::Scalar(255));
  img.setTo(cv::Scalar(190, 190, 190), truth);
  cv::rectangle(img, cv::Rect(300, 220, 40, 40), cv::Scalar(10, 10, 10), cv::FILLED);  // a marker inside
  const cv::Mat mask = RoiSegmenter(3).segment(img, roi_around(truth, 10));
  const double inter = cv::countNonZero(mask & truth), uni = cv::countNonZero(mask | truth);
  EXPECT_GT(inter / uni, 0.9);
  EXPECT_THROW(RoiSegmenter().segment(img, cv::Rect(700, 500, 10, 10)), std::invalid_argument);
}
