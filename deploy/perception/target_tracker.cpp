#include "deploy/perception/target_tracker.h"

#include <cmath>
#include <stdexcept>

#include <opencv2/calib3d.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/video/tracking.hpp>

namespace wm::deploy {
namespace {

cv::Matx33d to33(const cv::Matx23d& a) {
  return {a(0, 0), a(0, 1), a(0, 2), a(1, 0), a(1, 1), a(1, 2), 0, 0, 1};
}
cv::Matx23d to23(const cv::Matx33d& a) { return {a(0, 0), a(0, 1), a(0, 2), a(1, 0), a(1, 1), a(1, 2)}; }

// Rotation by `deg` and scaling by `s` about point c.
cv::Matx33d about(cv::Point2d c, double deg, double s) {
  const double r = deg * M_PI / 180.0, a = s * std::cos(r), b = s * std::sin(r);
  return {a, -b, c.x - a * c.x + b * c.y, b, a, c.y - b * c.x - a * c.y, 0, 0, 1};
}

std::vector<uint8_t> dilate_region(const std::vector<uint8_t>& region, int margin) {
  std::vector<uint8_t> out(size_t(kCells), 0);
  for (int c = 0; c < kCells; ++c) {
    if (!region[size_t(c)]) continue;
    const int y = c / kGrid, x = c % kGrid;
    for (int yy = std::max(0, y - margin); yy <= std::min(kGrid - 1, y + margin); ++yy)
      for (int xx = std::max(0, x - margin); xx <= std::min(kGrid - 1, x + margin); ++xx)
        out[size_t(yy * kGrid + xx)] = 1;
  }
  return out;
}

}  // namespace

TargetTracker::TargetTracker(nn::Backbone& backbone, const Intrinsics& intrinsics, TrackerOptions options)
    : backbone_(backbone), intrinsics_(intrinsics), opt_(std::move(options)) {
  opt_.aligned_match.max_offset_cells = std::max(opt_.aligned_match.max_offset_cells, 0.0);
  opt_.direct_match.max_offset_cells = std::max(opt_.direct_match.max_offset_cells, 0.0);
}

void TargetTracker::set_goal(const cv::Mat& goal_rgb, const cv::Mat& goal_mask) {
  if (goal_mask.type() != CV_8U || goal_mask.size() != goal_rgb.size())
    throw std::invalid_argument(
        "TargetTracker::set_goal: the goal mask must be CV_8U and the goal image's size");
  describe_frame(backbone_, goal_rgb, goal_, scratch_);
  goal_mask_ = goal_mask.clone();
  grid_coverage(goal_mask_, goal_coverage_);
  goal_region_.assign(size_t(kCells), 0);
  int n = 0;
  for (int c = 0; c < kCells; ++c)
    if (goal_coverage_[size_t(c)] >= opt_.region_coverage) goal_region_[size_t(c)] = 1, ++n;
  if (n == 0) throw std::invalid_argument("TargetTracker::set_goal: the goal mask covers no grid cell");
  const cv::Moments mom = cv::moments(goal_mask_, true);
  goal_reference_ = {mom.m10 / mom.m00, mom.m01 / mom.m00};
  cv::Mat gray;
  cv::cvtColor(goal_rgb, gray, cv::COLOR_RGB2GRAY);
  cv::resize(gray, goal_gray_, cv::Size(gray.cols / 2, gray.rows / 2), 0, 0, cv::INTER_AREA);
  cv::Mat half_mask;
  cv::resize(goal_mask_, half_mask, goal_gray_.size(), 0, 0, cv::INTER_NEAREST);
  // The outline and a 2 px band beyond it: on a plain target (a white board) the outline's contrast is
  // much of what there is to align, and the thin band of background hardly biases it.
  cv::dilate(half_mask, goal_refine_mask_, cv::getStructuringElement(cv::MORPH_ELLIPSE, cv::Size(5, 5)));
  cv::resize(goal_gray_, goal_gray_coarse_, cv::Size(goal_gray_.cols / 2, goal_gray_.rows / 2), 0, 0,
             cv::INTER_AREA);
  cv::resize(goal_refine_mask_, goal_refine_mask_coarse_, goal_gray_coarse_.size(), 0, 0, cv::INTER_NEAREST);
  build_goal_views(goal_rgb);
  has_goal_ = true;
  has_last_ = false;
}

void TargetTracker::photometric_refine(const cv::Mat& rgb) {
  cv::Mat gray;
  cv::cvtColor(rgb, gray, cv::COLOR_RGB2GRAY);
  cv::resize(gray, current_gray_, goal_gray_.size(), 0, 0, cv::INTER_AREA);
  cv::resize(current_gray_, current_gray_coarse_, goal_gray_coarse_.size(), 0, 0, cv::INTER_AREA);
  // Coarse to fine: quarter resolution widens the basin of convergence, half resolution sets the accuracy.
  // Started from the similarity: a homography fitted to cell-centre matches can carry a wild perspective
  // part that sends ECC astray, while ECC finds the perspective of a plane itself.
  cv::Matx33d h = result_.goal_to_current_similarity;
  double rho = 0;
  for (int level = 0; level < 2; ++level) {
    const cv::Mat& tmpl = level == 0 ? goal_gray_coarse_ : goal_gray_;
    const cv::Mat& input = level == 0 ? current_gray_coarse_ : current_gray_;
    const cv::Mat& mask = level == 0 ? goal_refine_mask_coarse_ : goal_refine_mask_;
    const double sx = double(tmpl.cols) / rgb.cols, sy = double(tmpl.rows) / rgb.rows;
    const cv::Matx33d S(sx, 0, 0, 0, sy, 0, 0, 0, 1);
    cv::Mat warp(S * h * S.inv());
    // ECC's mask marks valid pixels of the INPUT image (it is warped back with the input): the goal
    // region carried into the current frame by the starting estimate.
    cv::warpPerspective(mask, input_mask_, warp, input.size(), cv::INTER_NEAREST, cv::BORDER_CONSTANT, 0);
    warp.convertTo(warp, CV_32F);
    if (!opt_.refine_homography) warp = warp.rowRange(0, 2).clone();
    try {
      rho = cv::findTransformECC(
          tmpl, input, warp, opt_.refine_homography ? cv::MOTION_HOMOGRAPHY : cv::MOTION_AFFINE,
          cv::TermCriteria(cv::TermCriteria::COUNT | cv::TermCriteria::EPS, opt_.refine_iterations, 1e-4),
          input_mask_, 3);
    } catch (const cv::Exception&) {
      return;  // did not converge (OpenCV throws when the correlation degenerates)
    }
    cv::Matx33d w = cv::Matx33d::eye();
    warp.convertTo(cv::Mat(warp.rows, 3, CV_64F, w.val), CV_64F);
    h = S.inv() * w * S;
  }
  if (!(rho >= opt_.refine_min_correlation)) return;
  cv::Matx33d refined = h;
  refined *= 1.0 / refined(2, 2);
  // How far the refinement moved the goal region's bounding-box corners.
  const cv::Rect box = cv::boundingRect(goal_mask_);
  double moved = 0;
  for (cv::Point2d p : {cv::Point2d(box.x, box.y), cv::Point2d(box.br().x, box.y),
                        cv::Point2d(box.x, box.br().y), cv::Point2d(box.br().x, box.br().y)}) {
    const cv::Vec3d a = refined * cv::Vec3d(p.x, p.y, 1),
                    b = result_.goal_to_current_similarity * cv::Vec3d(p.x, p.y, 1);
    moved = std::max(moved, std::hypot(a[0] / a[2] - b[0] / b[2], a[1] / a[2] - b[1] / b[2]));
  }
  if (moved > opt_.refine_max_shift_cells * current_.cell_width()) return;
  result_.goal_to_current = refined;
  // The similarity the homography induces at the goal reference point: its local Jacobian's closest
  // similarity, with the reference point mapped exactly.
  const cv::Point2d c = goal_reference_;
  const cv::Vec3d m = refined * cv::Vec3d(c.x, c.y, 1);
  const double w = m[2], u = m[0] / w, v = m[1] / w;
  const double j00 = (refined(0, 0) - u * refined(2, 0)) / w, j01 = (refined(0, 1) - u * refined(2, 1)) / w;
  const double j10 = (refined(1, 0) - v * refined(2, 0)) / w, j11 = (refined(1, 1) - v * refined(2, 1)) / w;
  const double a = 0.5 * (j00 + j11), b = 0.5 * (j10 - j01);
  result_.goal_to_current_similarity = {a, -b, u - a * c.x + b * c.y, b, a, v - b * c.x - a * c.y, 0, 0, 1};
}

bool TargetTracker::align(const cv::Mat& rgb, cv::Matx33d predicted, int passes,
                          const MatchOptions& first_pass) {
  bool ok = false;
  for (int pass = 0; pass < passes; ++pass) {
    // warped(p) = current(predicted · p): the current frame seen in the goal's frame.
    cv::warpAffine(rgb, warped_rgb_, cv::Mat(to23(predicted)), rgb.size(),
                   cv::INTER_LINEAR | cv::WARP_INVERSE_MAP, cv::BORDER_CONSTANT, cv::Scalar(0, 0, 0));
    describe_frame(backbone_, warped_rgb_, warped_, scratch_);
    const MatchOptions& mo = pass == 0 ? first_pass : opt_.aligned_match;
    aligned_matches_ = mutual_matches(goal_, goal_region_, warped_, all_cells_, mo);
    SimilarityEstimate est = estimate_similarity(aligned_matches_, warped_.cell_width(), opt_.similarity);
    result_.similarity = est;
    if (!est.valid) return false;
    predicted = predicted * to33(est.goal_to_current);
    ok = true;
  }
  result_.goal_to_current_similarity = predicted;
  // Perspective: a homography through the same inliers, mapped into the current frame.
  cv::Matx33d H = predicted;
  if (result_.similarity.inliers >= opt_.homography_min_inliers) {
    const cv::Matx33d last_pred = predicted * to33(result_.similarity.goal_to_current).inv();
    std::vector<cv::Point2f> from, to;
    for (size_t i = 0; i < aligned_matches_.size(); ++i)
      if (result_.similarity.inlier_flags[i]) {
        const cv::Point2d& w = aligned_matches_[i].current_px;
        const cv::Vec3d p = last_pred * cv::Vec3d(w.x, w.y, 1);
        from.emplace_back(aligned_matches_[i].goal_px);
        to.emplace_back(float(p[0] / p[2]), float(p[1] / p[2]));
      }
    cv::Mat h = cv::findHomography(from, to, 0);
    if (!h.empty()) {
      cv::Matx33d hm(h);
      hm *= 1.0 / hm(2, 2);
      const double det = hm(0, 0) * hm(1, 1) - hm(0, 1) * hm(1, 0);
      const double sdet = predicted(0, 0) * predicted(1, 1) - predicted(0, 1) * predicted(1, 0);
      // Keep it only when it stays a mild perspective of the similarity (no folding, no wild horizon).
      if (det > 0 && std::abs(std::log(det / sdet)) < 0.5 && std::abs(hm(2, 0)) < 3e-4 &&
          std::abs(hm(2, 1)) < 3e-4)
        H = hm;
    }
  }
  result_.goal_to_current = H;
  return ok;
}

bool TargetTracker::full_association(const cv::Mat& rgb) {
  int best_inliers = -1;
  cv::Matx33d best = cv::Matx33d::eye();
  for (const GoalView& v : goal_views_) {
    const std::vector<Match> m = mutual_matches(v.grid, v.region, current_, all_cells_, opt_.match);
    const SimilarityEstimate est = estimate_similarity(m, current_.cell_width(), opt_.similarity);
    if (est.valid && est.inliers > best_inliers) {
      best_inliers = est.inliers;
      best = to33(est.goal_to_current) * v.goal_to_view;  // goal → view → current
    }
  }
  if (best_inliers < 0) return false;
  return align(rgb, best, opt_.refine_passes, opt_.aligned_match);
}

void TargetTracker::build_goal_views(const cv::Mat& goal_rgb) {
  std::vector<cv::Matx33d> views;
  const cv::Point2d c = goal_reference_;
  for (double deg : opt_.association_rotations)
    for (double s : opt_.association_scales) views.push_back(about(c, deg, s));
  if (opt_.association_tilt != 1.0)
    for (double deg : opt_.association_rotations)
      for (double dir : {0.0, 45.0, 90.0, 135.0}) {
        // Foreshortening by t along direction `dir` through the reference point, then the rotation.
        const double r = dir * M_PI / 180, cr = std::cos(r), sr = std::sin(r), t = opt_.association_tilt;
        const cv::Matx22d R(cr, -sr, sr, cr), D(t, 0, 0, 1), L = R * D * R.t();
        const cv::Matx33d tilt(L(0, 0), L(0, 1), c.x - L(0, 0) * c.x - L(0, 1) * c.y, L(1, 0), L(1, 1),
                               c.y - L(1, 0) * c.x - L(1, 1) * c.y, 0, 0, 1);
        views.push_back(about(c, deg, 1.0) * tilt);
      }
  goal_views_.resize(views.size());
  cv::Mat image, mask;
  std::vector<float> coverage;
  for (size_t i = 0; i < views.size(); ++i) {
    GoalView& v = goal_views_[i];
    v.goal_to_view = views[i];
    cv::warpAffine(goal_rgb, image, cv::Mat(to23(views[i])), goal_rgb.size(), cv::INTER_LINEAR,
                   cv::BORDER_CONSTANT);
    cv::warpAffine(goal_mask_, mask, cv::Mat(to23(views[i])), goal_mask_.size(), cv::INTER_NEAREST,
                   cv::BORDER_CONSTANT);
    describe_frame(backbone_, image, v.grid, scratch_);
    grid_coverage(mask, coverage);
    v.region.assign(size_t(kCells), 0);
    for (int k = 0; k < kCells; ++k)
      v.region[size_t(k)] = coverage[size_t(k)] >= opt_.region_coverage ? 1 : 0;
  }
}

bool TargetTracker::direct(const cv::Matx33d& predicted, int min_inliers) {
  const std::vector<Match> m =
      mutual_matches(goal_, goal_region_, current_, all_cells_, opt_.direct_match, predicted);
  const SimilarityEstimate est = estimate_similarity(m, current_.cell_width(), opt_.similarity);
  if (!est.valid || est.inliers < min_inliers) return false;
  const cv::Matx33d s = to33(est.goal_to_current);
  // Keep the perspective part of a homography estimate, re-expressed around the new similarity.
  result_.goal_to_current = s * result_.goal_to_current_similarity.inv() * result_.goal_to_current;
  result_.goal_to_current_similarity = s;
  result_.similarity = est;
  return true;
}

void TargetTracker::finish(bool reliable) {
  result_.reliable = reliable;
  result_.full_frame_fallback = !reliable;
  if (reliable) {
    cv::warpPerspective(goal_mask_, result_.mask, cv::Mat(result_.goal_to_current), goal_mask_.size(),
                        cv::INTER_NEAREST, cv::BORDER_CONSTANT, 0);
    result_.e = servo_vector(to23(result_.goal_to_current_similarity), goal_reference_, intrinsics_);
    grid_coverage(result_.mask, result_.grid_mask);
    last_region_.assign(size_t(kCells), 0);
    for (int c = 0; c < kCells; ++c) last_region_[size_t(c)] = result_.grid_mask[size_t(c)] > 0 ? 1 : 0;
    last_similarity_ = result_.goal_to_current_similarity;
    has_last_ = true;
  } else {
    result_.mask = cv::Mat(goal_mask_.size(), CV_8U, cv::Scalar(255));
    result_.grid_mask.assign(size_t(kCells), 1.f);
    result_.e = {0, 0, 0, 0};
    // No estimate: nothing from an earlier frame (or trajectory) may pass for one.
    result_.goal_to_current = result_.goal_to_current_similarity = cv::Matx33d::eye();
  }
}

const TrackResult& TargetTracker::associate(const cv::Mat& rgb) {
  if (!has_goal_) throw std::logic_error("TargetTracker: set_goal() before associate()");
  has_last_ = false;
  failures_ = 0;
  return track(rgb);
}

const TrackResult& TargetTracker::track(const cv::Mat& rgb) {
  if (!has_goal_) throw std::logic_error("TargetTracker: set_goal() before track()");
  if (rgb.size() != goal_mask_.size())
    throw std::invalid_argument("TargetTracker::track: frame size differs from the goal's");
  describe_frame(backbone_, rgb, current_, scratch_);
  result_.reassociated = false;
  bool ok = false;
  if (has_last_) {
    // Causal prediction: the previous frame's target cells matched into this frame near where they were.
    cv::Matx33d predicted = last_similarity_;
    const std::vector<Match> step = mutual_matches(
        previous_, last_region_, current_, dilate_region(last_region_, opt_.search_margin), opt_.match);
    const SimilarityEstimate est = estimate_similarity(step, current_.cell_width(), opt_.similarity);
    if (est.valid) predicted = to33(est.goal_to_current) * predicted;
    // The current frame warped into the goal's frame by the prediction, matched with a tight gate; then
    // the goal matched straight into this frame around that estimate (no interpolation bias at zero error).
    if (align(rgb, predicted, opt_.refine_passes, opt_.aligned_match)) {
      direct(result_.goal_to_current_similarity, result_.similarity.inliers / 2);
      ok = true;
    }
  }
  if (!ok) {
    result_.reassociated = true;
    if (full_association(rgb)) {
      direct(result_.goal_to_current_similarity, result_.similarity.inliers / 2);
      ok = true;
    }
  }
  // A weakly supported causal estimate may be a wrong lock (a rectangular board matched upside down or a
  // quarter turn off): challenge it with a full association and keep whichever has clearly more support.
  bool switched = false;
  if (ok && !result_.reassociated && result_.similarity.inliers < opt_.verify_below_inliers) {
    const TrackResult causal = result_;
    if (full_association(rgb)) direct(result_.goal_to_current_similarity, result_.similarity.inliers / 2);
    if (result_.similarity.valid &&
        result_.similarity.inliers >= opt_.switch_ratio * causal.similarity.inliers) {
      result_.reassociated = switched = true;
    } else {
      result_ = causal;
    }
  }
  if (ok && opt_.photometric_refine) photometric_refine(rgb);
  if (ok && has_last_ && !switched) {
    const cv::Matx33d& a = result_.goal_to_current_similarity;
    const double step =
        std::atan2(a(1, 0), a(0, 0)) - std::atan2(last_similarity_(1, 0), last_similarity_(0, 0));
    if (std::abs(std::remainder(step, 2 * M_PI)) > opt_.max_step_rotation_deg * M_PI / 180.0) ok = false;
  }
  failures_ = ok ? 0 : failures_ + 1;
  finish(ok);
  if (failures_ >= opt_.max_failures) has_last_ = false;
  previous_ = current_;
  return result_;
}

}  // namespace wm::deploy
