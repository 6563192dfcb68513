// The external evaluator's closed-loop metrics (SPEC §8): per-frame tag errors and PnP pose error, the
// stopping supervisor, per-trial metrics and their aggregation, on hand-made trajectories whose answers are
// worked out in the comments.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <numbers>
#include <stdexcept>
#include <vector>

#include <opencv2/calib3d.hpp>

#include "train/closed_loop_metrics.h"
#include "train/stop_supervisor.h"
#include "train/tag_errors.h"

using namespace wm;
using namespace wm::train;

namespace {

constexpr double kMissing = std::numeric_limits<double>::quiet_NaN();

// A trial whose other per-frame errors are fixed multiples of E_corner, so the value at any step is known:
// E_tag = E/500, translation = 2·E mm, rotation = 0.1·E deg; NaN stays NaN (no corners).
TrialSeries series_from_corner_rmse(const std::vector<double>& corner_rmse,
                                    const std::vector<double>& learned = {}) {
  TrialSeries s;
  s.corner_rmse_px = corner_rmse;
  for (const double e : corner_rmse) {
    s.tag_error.push_back(e / 500);
    s.translation_mm.push_back(2 * e);
    s.rotation_deg.push_back(0.1 * e);
  }
  s.learned_error = learned;
  return s;
}

// A series with corners everywhere and the given E_tag and d(ê), for the correlation tests.
TrialSeries series_from_tag_error(const std::vector<double>& tag, const std::vector<double>& learned) {
  TrialSeries s;
  for (const double e : tag) {
    s.corner_rmse_px.push_back(100);
    s.tag_error.push_back(e);
    s.translation_mm.push_back(1);
    s.rotation_deg.push_back(1);
  }
  s.learned_error = learned;
  return s;
}

TagCorners project_tag(const deploy::Pose& camera_T_tag, const deploy::Intrinsics& K, double side) {
  const double s = side / 2;
  const std::vector<cv::Point3d> object = {{-s, s, 0}, {s, s, 0}, {s, -s, 0}, {-s, -s, 0}};
  const Eigen::AngleAxisd rotation(camera_T_tag.linear());
  const Eigen::Vector3d r = rotation.axis() * rotation.angle();
  const cv::Mat rvec = (cv::Mat_<double>(3, 1) << r.x(), r.y(), r.z());
  const Eigen::Vector3d t = camera_T_tag.translation();
  const cv::Mat tvec = (cv::Mat_<double>(3, 1) << t.x(), t.y(), t.z());
  const cv::Matx33d camera(K.fx, 0, K.cx, 0, K.fy, K.cy, 0, 0, 1);
  std::vector<cv::Point2d> image;
  cv::projectPoints(object, rvec, tvec, camera, cv::noArray(), image);
  return {image[0], image[1], image[2], image[3]};
}

}  // namespace

// ---- per-frame errors ----------------------------------------------------------------------------------

TEST(TagErrors, ShiftedSquare) {
  // Every corner shifted by (3, 4) px: ‖d‖ = 5 for each, so E_corner = sqrt(mean 25) = 5 px.
  // E_tag with fx = 500, fy = 400: per corner (3/500)² + (4/400)² = 3.6e-5 + 1e-4 = 1.36e-4; summed over 4
  // = 5.44e-4; sqrt = 0.0233238075793812 (python3 -c "import numpy; print(numpy.sqrt(5.44e-4))"). The
  // principal point cancels in the difference.
  const TagCorners goal = {cv::Point2d(100, 100), {200, 100}, {200, 200}, {100, 200}};
  TagCorners current = goal;
  for (auto& c : current) c += cv::Point2d(3, 4);
  deploy::Intrinsics K;
  K.fx = 500, K.fy = 400, K.cx = 321, K.cy = 239;
  EXPECT_DOUBLE_EQ(corner_rmse_px(current, goal), 5.0);
  EXPECT_NEAR(normalized_tag_error(current, goal, K), 0.0233238075793812, 1e-15);
  EXPECT_DOUBLE_EQ(corner_rmse_px(goal, goal), 0.0);
}

TEST(TagErrors, PnpPoseErrorOfKnownPosePair) {
  // Goal: tag 0.5 m in front of the camera, facing it (tag z out toward the camera = Rx(180°)). Current:
  // 20° more about an oblique axis, moved by 0.1·(3, −2, 6)/7 m: exactly 100 mm (‖(3, −2, 6)‖ = 7).
  const deploy::Intrinsics K;
  const double side = 0.066125;
  deploy::Pose goal = deploy::Pose::Identity();
  goal.linear() = Eigen::AngleAxisd(std::numbers::pi, Eigen::Vector3d::UnitX()).toRotationMatrix();
  goal.translation() = Eigen::Vector3d(0.02, -0.01, 0.5);
  deploy::Pose current = deploy::Pose::Identity();
  const double angle = 20.0 * std::numbers::pi / 180.0;
  current.linear() =
      Eigen::AngleAxisd(angle, Eigen::Vector3d(1, 1, 0.5).normalized()).toRotationMatrix() * goal.linear();
  current.translation() = goal.translation() + 0.1 * Eigen::Vector3d(3, -2, 6) / 7.0;

  const TagCorners goal_corners = project_tag(goal, K, side);
  const TagCorners current_corners = project_tag(current, K, side);
  const deploy::Pose recovered = tag_pose_from_corners(goal_corners, K, side);
  EXPECT_LT((recovered.translation() - goal.translation()).norm(), 1e-6);  // m
  EXPECT_LT(pose_error(recovered, goal).rotation_deg, 1e-4);

  const PoseError e = tag_pose_error(current_corners, goal_corners, K, side);
  EXPECT_NEAR(e.translation_mm, 100.0, 1e-3);
  EXPECT_NEAR(e.rotation_deg, 20.0, 1e-3);
}

TEST(TagErrors, PoseErrorOfPoses) {
  // 90° about z and a (30, 40, 0) mm shift: 50 mm, 90°; identical poses: 0, 0.
  deploy::Pose a = deploy::Pose::Identity(), b = deploy::Pose::Identity();
  a.linear() = Eigen::AngleAxisd(std::numbers::pi / 2, Eigen::Vector3d::UnitZ()).toRotationMatrix();
  a.translation() = Eigen::Vector3d(0.03, 0.04, 0);
  const PoseError e = pose_error(a, b);
  EXPECT_NEAR(e.translation_mm, 50.0, 1e-9);
  EXPECT_NEAR(e.rotation_deg, 90.0, 1e-9);
  EXPECT_NEAR(pose_error(a, a).rotation_deg, 0.0, 1e-9);
  EXPECT_THROW(tag_pose_from_corners(TagCorners{}, deploy::Intrinsics{}, 0.0), std::invalid_argument);
}

// ---- stopping supervisor -------------------------------------------------------------------------------

namespace {

// Frames 0 … 9 strictly decreasing (1, 1/2, …, 1/10): the best is 0.1 (1.0/10 rounds to the double 0.1) at
// frame 9.
void feed_decreasing_prefix(StopSupervisor& s) {
  for (int t = 0; t < 10; ++t) ASSERT_FALSE(s.update(1.0 / (t + 1)));
}

// Non-decreasing updates after the best 0.1: ties with the best, rises, and drops relative to the previous
// frame that stay above the best; none is a new minimum.
double stalled_value(int k) {
  const double pattern[] = {0.1, 0.3, 0.2, 0.15, 0.1000001};
  return pattern[k % 5];
}

}  // namespace

TEST(StopSupervisor, FiftyUpdatesWithoutNewMinimumStop) {
  // Best at frame 9; frames 10 … 59 are 50 updates without a new minimum → stops at frame 59.
  StopSupervisor s;
  feed_decreasing_prefix(s);
  for (int k = 0; k < 49; ++k) ASSERT_FALSE(s.update(stalled_value(k))) << "update " << k;
  EXPECT_EQ(s.updates_since_best(), 49);
  EXPECT_TRUE(s.update(stalled_value(49)));
  EXPECT_EQ(s.reason(), StopReason::kTagErrorStalled);
  EXPECT_EQ(s.stop_frame(), 59);
  EXPECT_EQ(s.last_valid_frame(), 59);
  EXPECT_EQ(*s.best_tag_error(), 0.1);
  EXPECT_THROW(s.update(0.05), std::logic_error);
}

TEST(StopSupervisor, FortyNineUpdatesWithoutNewMinimumDoNotStop) {
  // 49 stalled updates (frames 10 … 58), then a new minimum at frame 59 resets the run: 49 more still run.
  StopSupervisor s;
  feed_decreasing_prefix(s);
  for (int k = 0; k < 49; ++k) ASSERT_FALSE(s.update(stalled_value(k)));
  EXPECT_FALSE(s.update(0.09));
  EXPECT_EQ(s.updates_since_best(), 0);
  for (int k = 0; k < 49; ++k) ASSERT_FALSE(s.update(0.09));  // ties with the new best
  EXPECT_FALSE(s.stopped());
  EXPECT_EQ(s.reason(), StopReason::kRunning);
  EXPECT_EQ(s.stop_frame(), std::nullopt);
  EXPECT_TRUE(s.update(0.2));  // the 50th: frame 59 + 50 = 109
  EXPECT_EQ(s.stop_frame(), 109);
}

TEST(StopSupervisor, ThirtyMissingFramesStopAtTheLastValidFrame) {
  // Frames 0 … 4 valid and improving, 5 … 34 missing (30 frames) → stops at frame 34, final frame 4.
  StopSupervisor s;
  for (int t = 0; t < 5; ++t) ASSERT_FALSE(s.update(1.0 - 0.1 * t));
  for (int t = 5; t < 34; ++t) ASSERT_FALSE(s.update(std::nullopt)) << "frame " << t;
  EXPECT_EQ(s.consecutive_missing(), 29);
  EXPECT_TRUE(s.update(std::nullopt));
  EXPECT_EQ(s.reason(), StopReason::kCornersMissing);
  EXPECT_EQ(s.stop_frame(), 34);
  EXPECT_EQ(s.last_valid_frame(), 4);

  // 29 missing frames then corners again: the missing run resets.
  StopSupervisor t;
  ASSERT_FALSE(t.update(1.0));
  for (int k = 0; k < 29; ++k) ASSERT_FALSE(t.update(std::nullopt));
  EXPECT_FALSE(t.update(0.5));
  EXPECT_EQ(t.consecutive_missing(), 0);
  EXPECT_EQ(t.last_valid_frame(), 30);
}

TEST(StopSupervisor, MissingFramesCountTowardTheStallRun) {
  // Best 0.5 at frame 0; 25 stalled valid frames (1 … 25), 20 missing (26 … 45), then stalled valid frames:
  // the 50th update without a new minimum is frame 50, which stops for the stall rule, final frame 50.
  StopSupervisor s;
  ASSERT_FALSE(s.update(0.5));
  for (int k = 0; k < 25; ++k) ASSERT_FALSE(s.update(0.6));
  for (int k = 0; k < 20; ++k) ASSERT_FALSE(s.update(std::nullopt));
  for (int k = 0; k < 4; ++k) ASSERT_FALSE(s.update(0.6));
  EXPECT_TRUE(s.update(0.6));
  EXPECT_EQ(s.reason(), StopReason::kTagErrorStalled);
  EXPECT_EQ(s.stop_frame(), 50);
  EXPECT_EQ(s.last_valid_frame(), 50);
}

TEST(StopSupervisor, ConfigurableThresholdsReplayAndRefusals) {
  // stall 3, missing 2. Replay: best 0.4 at 1, frame 2 ties, frame 3 missing, frame 4 missing → the missing
  // rule fires at frame 4 (2 missing); the stall run is also 3 there, and the missing reason wins.
  const std::vector<double> tag = {0.5, 0.4, 0.4, kMissing, kMissing, 0.1};
  const StopReplay r = replay_stop_supervisor(tag, {.stall_updates = 3, .missing_frames = 2});
  EXPECT_EQ(r.reason, StopReason::kCornersMissing);
  EXPECT_EQ(r.stop_frame, 4);
  EXPECT_EQ(r.last_valid_frame, 2);
  EXPECT_EQ(stop_reason_name(r.reason), "corners_missing");

  // The defaults on a sequence that never stalls nor loses the tag long enough: still running.
  const StopReplay running = replay_stop_supervisor(std::vector<double>{0.3, kMissing, 0.2, 0.1});
  EXPECT_EQ(running.reason, StopReason::kRunning);
  EXPECT_EQ(running.stop_frame, std::nullopt);
  EXPECT_EQ(running.last_valid_frame, 3);

  // No frame with corners at all: stops on the 30th missing frame with no valid frame to report.
  const StopReplay lost = replay_stop_supervisor(std::vector<double>(40, kMissing));
  EXPECT_EQ(lost.stop_frame, 29);
  EXPECT_EQ(lost.last_valid_frame, std::nullopt);

  EXPECT_THROW(StopSupervisor({.stall_updates = 0}), std::invalid_argument);
  StopSupervisor s;
  EXPECT_THROW(s.update(-0.1), std::invalid_argument);
  EXPECT_THROW(s.update(std::numeric_limits<double>::infinity()), std::invalid_argument);
}

// ---- per-trial metrics ---------------------------------------------------------------------------------

TEST(TrialMetrics, ConvergenceAtExactlyTenPercent) {
  // E_corner(0) = 400 → the region is E ≤ 40 (0.1·400 = 40 exactly in binary64).
  const TrialMetrics on_boundary = trial_metrics(series_from_corner_rmse({400, 200, 40, 45}));
  EXPECT_TRUE(on_boundary.converged);
  EXPECT_FALSE(on_boundary.retained);  // final 45 > 40
  EXPECT_EQ(on_boundary.best_step, 2);

  const TrialMetrics just_outside = trial_metrics(series_from_corner_rmse({400, 200, 40.0001}));
  EXPECT_FALSE(just_outside.converged);
  EXPECT_FALSE(just_outside.retained);
}

TEST(TrialMetrics, RetentionUsesTheLastValidFrame) {
  // Frames 4, 5 lost: the final valid frame is 3 with E = 35 ≤ 40 → retained. Best 30 at step 2, so the best
  // translation is 2·30 = 60 mm and rotation 0.1·30 = 3°; rebound (35 − 30)/30 = 1/6.
  const TrialMetrics kept = trial_metrics(series_from_corner_rmse({400, 100, 30, 35, kMissing, kMissing}));
  EXPECT_TRUE(kept.converged);
  EXPECT_TRUE(kept.retained);
  EXPECT_EQ(kept.final_valid_step, 3);
  EXPECT_DOUBLE_EQ(kept.final_rmse_px, 35);
  EXPECT_EQ(kept.best_step, 2);
  EXPECT_DOUBLE_EQ(kept.best_rmse_px, 30);
  EXPECT_DOUBLE_EQ(kept.best_translation_mm, 60);
  EXPECT_DOUBLE_EQ(kept.best_rotation_deg, 3);
  EXPECT_DOUBLE_EQ(*kept.rebound, 5.0 / 30.0);

  // Reached 30 but the last valid frame is 45 > 40 (the missing frame after it does not count): not retained;
  // rebound (45 − 30)/30 = 0.5 is still reported for the trial.
  const TrialMetrics lost = trial_metrics(series_from_corner_rmse({400, 30, 39, 45, kMissing}));
  EXPECT_TRUE(lost.converged);
  EXPECT_FALSE(lost.retained);
  EXPECT_DOUBLE_EQ(*lost.rebound, 0.5);
}

TEST(TrialMetrics, BestStepIsTheEarliestMinimum) {
  // 20 at steps 2 and 4: t★ = 2; the final valid frame 20 gives rebound 0.
  const TrialMetrics m = trial_metrics(series_from_corner_rmse({300, 50, 20, 25, 20}));
  EXPECT_EQ(m.best_step, 2);
  EXPECT_DOUBLE_EQ(*m.rebound, 0.0);
  EXPECT_TRUE(m.retained);
}

TEST(TrialMetrics, PostMinimumSignsWithTies) {
  // Best 10 at step 1 (the tie at step 2 comes later). Steps after t★:
  //   t=2: 10 vs 10 → ≤ yes, < no      t=3: 12 vs 10 → no, no     t=4: 12 vs 12 → yes, no
  //   t=5: 11 vs 12 → yes, yes          t=6: 13 vs 11 → no, no     t=7: 10.5 vs 13 → yes, yes
  // 6 steps: non-increase 4/6 = 66.67 %, strict decrease 2/6 = 33.33 %.
  const TrialMetrics m = trial_metrics(series_from_corner_rmse({400, 10, 10, 12, 12, 11, 13, 10.5}));
  EXPECT_EQ(m.best_step, 1);
  EXPECT_EQ(m.post_minimum_steps, 6);
  EXPECT_DOUBLE_EQ(*m.non_increase_pct, 400.0 / 6.0);
  EXPECT_DOUBLE_EQ(*m.strict_decrease_pct, 200.0 / 6.0);

  // Best at the final valid frame: no step after it → undefined.
  const TrialMetrics at_end = trial_metrics(series_from_corner_rmse({400, 300, 30, kMissing}));
  EXPECT_EQ(at_end.post_minimum_steps, 0);
  EXPECT_EQ(at_end.non_increase_pct, std::nullopt);
  EXPECT_EQ(at_end.strict_decrease_pct, std::nullopt);
}

TEST(TrialMetrics, PostMinimumWindowIsTheFirstFiftyUpdates) {
  // Best 10 at step 1, then 50 frames at 20 (steps 2 … 51), then 19, 18, …, 11 (steps 52 … 60).
  // Only steps 2 … 51 count: step 2 rises (20 > 10), steps 3 … 51 tie → non-increase 49/50 = 98 %, strict
  // 0 %. Counting the later strict decreases too would give 9 strict out of 59.
  std::vector<double> e = {400, 10};
  for (int k = 0; k < 50; ++k) e.push_back(20);
  for (int v = 19; v >= 11; --v) e.push_back(v);
  const TrialMetrics m = trial_metrics(series_from_corner_rmse(e));
  EXPECT_EQ(m.post_minimum_steps, 50);
  EXPECT_DOUBLE_EQ(*m.non_increase_pct, 98.0);
  EXPECT_DOUBLE_EQ(*m.strict_decrease_pct, 0.0);

  // A missing frame drops both steps that touch it: 12 vs 10 (no), [NaN], [NaN], 11 vs 11 (≤ yes, < no),
  // 13 vs 11 (no) → 3 counted steps, non-increase 1/3, strict 0.
  const TrialMetrics gap = trial_metrics(series_from_corner_rmse({400, 10, 12, kMissing, 11, 11, 13}));
  EXPECT_EQ(gap.post_minimum_steps, 3);
  EXPECT_DOUBLE_EQ(*gap.non_increase_pct, 100.0 / 3.0);
  EXPECT_DOUBLE_EQ(*gap.strict_decrease_pct, 0.0);
}

TEST(TrialMetrics, ProgressConsistencyAfterSmoothing) {
  // 11 frames → 7 full 5-frame windows. Smoothed d(ê) 0.834 0.734 0.644 0.566 0.486 0.382 0.326 and E_tag
  // 0.654 0.674 0.590 0.530 0.486 0.436 0.276 (the bump 0.9 at frame 5 swaps the first two ranks).
  // Expected values from numpy: np.corrcoef of the [i:i+5].sum()/5 windows → r = 0.9424276089111321;
  // Spearman: ranks 7 6 5 4 3 2 1 vs 6 7 5 4 3 2 1, one adjacent swap, ρ = 1 − 6·2/(7·48) =
  // 0.9642857142857143 (np.corrcoef of the ranks gives the same).
  const std::vector<double> learned = {1.0, 0.9, 0.85, 0.7, 0.72, 0.5, 0.45, 0.46, 0.3, 0.2, 0.22};
  const std::vector<double> tag = {0.8, 0.82, 0.6, 0.55, 0.5, 0.9, 0.4, 0.3, 0.33, 0.25, 0.1};
  const TrialMetrics m = trial_metrics(series_from_tag_error(tag, learned));
  EXPECT_NEAR(*m.pearson, 0.9424276089111321, 1e-12);
  EXPECT_NEAR(*m.spearman, 0.9642857142857143, 1e-12);

  // A frame without corners (whatever its d(ê)) is dropped before smoothing: the same numbers.
  TrialSeries with_gap = series_from_tag_error(tag, learned);
  with_gap.corner_rmse_px.insert(with_gap.corner_rmse_px.begin() + 4, kMissing);
  with_gap.tag_error.insert(with_gap.tag_error.begin() + 4, kMissing);
  with_gap.translation_mm.insert(with_gap.translation_mm.begin() + 4, kMissing);
  with_gap.rotation_deg.insert(with_gap.rotation_deg.begin() + 4, kMissing);
  with_gap.learned_error.insert(with_gap.learned_error.begin() + 4, 99.0);
  const TrialMetrics g = trial_metrics(with_gap);
  EXPECT_NEAR(*g.pearson, 0.9424276089111321, 1e-12);
  EXPECT_NEAR(*g.spearman, 0.9642857142857143, 1e-12);
}

TEST(TrialMetrics, ProgressConsistencyWithTiesAfterSmoothing) {
  // E_tag 9 8 7 6 5 9 4 3 → windows 35/5, 35/5, 31/5, 27/5 = 7, 7, 6.2, 5.4 (a tie: ranks 3.5 3.5 2 1);
  // d(ê) 1 … 8 → 3, 4, 5, 6 (ranks 1 2 3 4). By hand:
  //   Pearson: dx = .6 .6 −.2 −1, dy = −1.5 −.5 .5 1.5 → Σdxdy = −2.8, Σdx² = 1.76, Σdy² = 5,
  //            r = −2.8/√8.8 = −0.9438798074485389;
  //   Spearman: dx = 1 1 −.5 −1.5 → Σdxdy = −4.5, Σdx² = 4.5 → ρ = −4.5/√22.5 = −0.9486832980505138
  // (both confirmed with numpy corrcoef on the same windows and average ranks).
  const TrialMetrics m =
      trial_metrics(series_from_tag_error({9, 8, 7, 6, 5, 9, 4, 3}, {1, 2, 3, 4, 5, 6, 7, 8}));
  EXPECT_NEAR(*m.pearson, -0.9438798074485389, 1e-12);
  EXPECT_NEAR(*m.spearman, -0.9486832980505138, 1e-12);
  const std::vector<double> ranks = average_ranks(std::vector<double>{3, 1, 3, 2});
  EXPECT_EQ(ranks, (std::vector<double>{3.5, 1, 3.5, 2}));
}

TEST(TrialMetrics, MonotonePairGivesSpearmanOne) {
  // d(ê) = exp(−t/4), E_tag linear decreasing: both smoothed sequences strictly decrease → ρ = 1, while the
  // curvature keeps r below 1.
  std::vector<double> learned, tag;
  for (int t = 0; t < 30; ++t) {
    learned.push_back(std::exp(-t / 4.0));
    tag.push_back(1.0 - t / 30.0);
  }
  const TrialMetrics m = trial_metrics(series_from_tag_error(tag, learned));
  EXPECT_DOUBLE_EQ(*m.spearman, 1.0);
  EXPECT_LT(*m.pearson, 0.99);
  EXPECT_GT(*m.pearson, 0.5);
}

TEST(TrialMetrics, ProgressConsistencyUndefinedWithoutSignal) {
  // No learned signal (a baseline), fewer than 6 valid frames (< 2 smoothed pairs), or a constant d(ê).
  EXPECT_EQ(trial_metrics(series_from_corner_rmse({400, 300, 200})).pearson, std::nullopt);
  EXPECT_EQ(trial_metrics(series_from_tag_error({5, 4, 3, 2, 1}, {5, 4, 3, 2, 1})).spearman, std::nullopt);
  EXPECT_EQ(trial_metrics(series_from_tag_error({6, 5, 4, 3, 2, 1}, {1, 1, 1, 1, 1, 1})).pearson,
            std::nullopt);
}

TEST(TrialMetrics, BadInputIsRefusedNamingTheSizes) {
  TrialSeries s = series_from_corner_rmse({400, 300, 200, 100, 50});
  s.tag_error.pop_back();
  try {
    trial_metrics(s);
    FAIL() << "mismatched lengths accepted";
  } catch (const std::invalid_argument& e) {
    const std::string what = e.what();
    EXPECT_NE(what.find("corner_rmse_px has 5"), std::string::npos) << what;
    EXPECT_NE(what.find("tag_error has 4"), std::string::npos) << what;
  }
  TrialSeries short_learned = series_from_corner_rmse({400, 300, 200}, {1, 2});
  EXPECT_THROW(trial_metrics(short_learned), std::invalid_argument);
  EXPECT_THROW(trial_metrics(TrialSeries{}), std::invalid_argument);
  EXPECT_THROW(trial_metrics(series_from_corner_rmse({kMissing, 300, 200})), std::invalid_argument);
  TrialSeries no_tag = series_from_corner_rmse({400, 300, 200});
  no_tag.tag_error[1] = kMissing;  // corners but no E_tag
  EXPECT_THROW(trial_metrics(no_tag), std::invalid_argument);
  EXPECT_THROW(pearson_correlation(std::vector<double>{1, 2}, std::vector<double>{1}), std::invalid_argument);
}

// ---- aggregation and outputs ---------------------------------------------------------------------------

TEST(Aggregate, MeansAndSampleStds) {
  // T1 400 → 30 → 33: converged, retained (33 ≤ 40), rebound 0.1, post-min 1 step rising (0 %, 0 %).
  // T2 500 → 40 → 45: converged, retained (45 ≤ 50), rebound 0.125, post-min 0 %, 0 %.
  // T3 400 → 100 → 120 → 110: neither; post-min 120 > 100 no, 110 < 120 yes → 50 %, 50 %.
  // conv = ret = 2/3 = 66.67 %. Best RMSE 30, 40: mean 35, sample std √((25 + 25)/1) = 7.0711; translation
  // 60, 80: 70 ± 14.1421; rotation 3, 4: 3.5 ± 0.7071; rebound 0.1, 0.125: 0.1125 ± √(2·0.0125²) = 0.0177;
  // non-increase and strict decrease means (0 + 0 + 50)/3 = 16.67; no learned signal → no correlations.
  const std::vector<TrialMetrics> trials = {trial_metrics(series_from_corner_rmse({400, 30, 33})),
                                            trial_metrics(series_from_corner_rmse({500, 40, 45})),
                                            trial_metrics(series_from_corner_rmse({400, 100, 120, 110}))};
  const MethodAggregate a = aggregate_trials(trials);
  EXPECT_EQ(a.trials, 3);
  EXPECT_EQ(a.converged, 2);
  EXPECT_EQ(a.retained, 2);
  EXPECT_DOUBLE_EQ(*a.convergence_pct, 200.0 / 3.0);
  EXPECT_DOUBLE_EQ(*a.best_rmse_px.mean, 35.0);
  EXPECT_NEAR(*a.best_rmse_px.std, std::sqrt(50.0), 1e-12);
  EXPECT_NEAR(*a.best_translation_mm.std, std::sqrt(200.0), 1e-12);
  EXPECT_NEAR(*a.rebound.mean, 0.1125, 1e-15);
  EXPECT_NEAR(*a.rebound.std, 0.0125 * std::sqrt(2.0), 1e-15);
  EXPECT_EQ(a.non_increase_pct.count, 3);
  EXPECT_DOUBLE_EQ(*a.non_increase_pct.mean, 50.0 / 3.0);
  EXPECT_EQ(a.pearson.count, 0);

  EXPECT_EQ(
      closed_loop_table_row("WM-VS", a),
      "| WM-VS | 66.67% | 66.67% | 35.00 ± 7.07 | 70.00 ± 14.14 | 3.50 ± 0.71 | 0.1125 ± 0.0177 | 16.7 | "
      "16.7 | — | — |\n");
  const std::string header = closed_loop_table_header();
  // Same number of columns in the header, its rule and the row: 11 cells → 12 pipes per line.
  auto pipes = [](const std::string& line) { return std::count(line.begin(), line.end(), '|'); };
  EXPECT_EQ(pipes(header.substr(0, header.find('\n'))), 12);
  EXPECT_EQ(pipes(closed_loop_table_row("x", a)), 12);

  const nlohmann::json j = aggregate_json(a);
  EXPECT_DOUBLE_EQ(j["best_rmse_px"]["mean"].get<double>(), 35.0);
  EXPECT_EQ(j["best_rmse_px"]["n"], 2);
  EXPECT_TRUE(j["pearson"]["mean"].is_null());
  EXPECT_EQ(j["std_kind"], "sample");
}

TEST(Aggregate, NoConvergedTrialGivesNullNotNaN) {
  // Two trials that never reach 10 %; one of them has no post-minimum step. Single values have no std.
  const std::vector<TrialMetrics> trials = {trial_metrics(series_from_corner_rmse({400, 300, 350})),
                                            trial_metrics(series_from_corner_rmse({400, 300, 200}))};
  const MethodAggregate a = aggregate_trials(trials);
  EXPECT_EQ(a.converged, 0);
  EXPECT_DOUBLE_EQ(*a.convergence_pct, 0.0);
  EXPECT_EQ(a.best_rmse_px.mean, std::nullopt);
  EXPECT_EQ(a.non_increase_pct.count, 1);
  EXPECT_EQ(a.non_increase_pct.std, std::nullopt);

  const nlohmann::json j = aggregate_json(a);
  EXPECT_TRUE(j["best_rmse_px"]["mean"].is_null());
  EXPECT_TRUE(j["best_rmse_px"]["std"].is_null());
  EXPECT_TRUE(j["rebound"]["mean"].is_null());
  EXPECT_TRUE(j["spearman"]["mean"].is_null());
  const std::string text = j.dump();
  EXPECT_EQ(text.find("nan"), std::string::npos) << text;
  EXPECT_EQ(text.find("NaN"), std::string::npos) << text;
  EXPECT_EQ(nlohmann::json::parse(text), j);  // valid JSON that reads back the same

  EXPECT_EQ(closed_loop_table_row("BC-only", a),
            "| BC-only | 0.00% | 0.00% | — | — | — | — | 0.0 | 0.0 | — | — |\n");

  // No trial at all: the percentages are undefined too.
  const MethodAggregate none = aggregate_trials(std::vector<TrialMetrics>{});
  EXPECT_EQ(none.convergence_pct, std::nullopt);
  EXPECT_TRUE(aggregate_json(none)["retention_pct"].is_null());
  const nlohmann::json trial = trial_json(trials[1]);
  for (const auto& [key, value] : trial.items())
    EXPECT_FALSE(value.is_number_float() && !std::isfinite(value.get<double>())) << key;
}

TEST(Aggregate, PercentReduction) {
  // 400 → 40: (400 − 40)/400·100 = 90 %; getting worse is a negative reduction.
  EXPECT_DOUBLE_EQ(percent_reduction(400, 40), 90.0);
  EXPECT_DOUBLE_EQ(percent_reduction(10, 15), -50.0);
  EXPECT_THROW(percent_reduction(0, 1), std::invalid_argument);
  EXPECT_THROW(percent_reduction(10, kMissing), std::invalid_argument);
}
