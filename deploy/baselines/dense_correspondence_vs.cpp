#include "deploy/baselines/dense_correspondence_vs.h"

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <string>
#include <utility>

#include <Eigen/SVD>

#include "core/gemm.h"

namespace wm::deploy {
namespace {

using Matrix6d = Eigen::Matrix<double, 6, 6>;

std::string size_of(const cv::Mat& m) { return std::to_string(m.cols) + "×" + std::to_string(m.rows); }

void check_image(const cv::Mat& m, int type, const Intrinsics& k, const char* what) {
  if (m.empty()) throw std::invalid_argument(std::string("DenseCorrespondenceVs: the ") + what + " is empty");
  if (m.type() != type)
    throw std::invalid_argument(std::string("DenseCorrespondenceVs: the ") + what + " has OpenCV type " +
                                std::to_string(m.type()) + ", expected " + std::to_string(type));
  if (m.cols != k.width || m.rows != k.height)
    throw std::invalid_argument(std::string("DenseCorrespondenceVs: the ") + what + " is " + size_of(m) +
                                ", the camera is " + std::to_string(k.width) + "×" +
                                std::to_string(k.height));
}

void check_options(const DenseCorrespondenceVsOptions& o) {
  auto fail = [](const std::string& what) {
    throw std::invalid_argument("DenseCorrespondenceVsOptions: " + what);
  };
  if (!(o.gain > 0)) fail("gain must be > 0, got " + std::to_string(o.gain));
  if (!(o.min_similarity >= -1 && o.min_similarity <= 1))
    fail("min_similarity must lie in [−1, 1], got " + std::to_string(o.min_similarity));
  if (o.max_correspondences < 0) fail("max_correspondences must be ≥ 0 (0 = all)");
  // Three points fix the six-DoF twist; fewer leave L rank deficient.
  if (o.min_correspondences < 3)
    fail("min_correspondences must be ≥ 3, got " + std::to_string(o.min_correspondences));
  if (o.max_correspondences > 0 && o.max_correspondences < o.min_correspondences)
    fail("max_correspondences (" + std::to_string(o.max_correspondences) +
         ") is below min_correspondences (" + std::to_string(o.min_correspondences) + ")");
  if (!(o.min_depth > 0 && o.max_depth > o.min_depth))
    fail("need 0 < min_depth < max_depth, got " + std::to_string(o.min_depth) + ", " +
         std::to_string(o.max_depth));
  if (!(o.min_depth_coverage > 0 && o.min_depth_coverage <= 1))
    fail("min_depth_coverage must lie in (0, 1], got " + std::to_string(o.min_depth_coverage));
  if (o.robust_iterations < 0) fail("robust_iterations must be ≥ 0");
  if (!(o.huber_k > 0) || !(o.tukey_c > 0)) fail("huber_k and tukey_c must be > 0");
}

// Peak offset, in [−0.5, 0.5] cells, of a Gaussian through (−1, l), (0, c), (1, r), i.e. of a parabola
// through their logs: similarity falls off roughly like a Gaussian of the shift, and a parabola through
// the raw values would pull every offset toward zero.
double gaussian_peak(double l, double c, double r) {
  constexpr double kFloor = 1e-3;
  l = std::log(std::max(l, kFloor)), c = std::log(std::max(c, kFloor)), r = std::log(std::max(r, kFloor));
  const double curvature = l - 2 * c + r;
  if (curvature >= 0) return 0;  // not a maximum
  return std::clamp(0.5 * (l - r) / curvature, -0.5, 0.5);
}

}  // namespace

DenseCorrespondenceVs::DenseCorrespondenceVs(std::unique_ptr<nn::Backbone> backbone,
                                             const Intrinsics& intrinsics, const cv::Mat& goal_rgb,
                                             const DenseCorrespondenceVsOptions& options,
                                             const cv::Mat& goal_depth)
    : backbone_(std::move(backbone)), k_(intrinsics), opt_(options) {
  if (!backbone_) throw std::invalid_argument("DenseCorrespondenceVs: no backbone");
  check_options(opt_);
  check_image(goal_rgb, CV_8UC3, k_, "goal RGB image");
  describe_frame(*backbone_, goal_rgb, goal_, resize_scratch_);
  goal_cell_has_depth_.assign(size_t(kCells), 1);
  if (!goal_depth.empty()) {
    check_image(goal_depth, CV_32F, k_, "goal depth image");
    double z = 0;
    for (int c = 0; c < kCells; ++c)
      goal_cell_has_depth_[size_t(c)] = depth_at(goal_depth, goal_.centre(c), z);
  }
  similarity_.resize(size_t(kCells) * size_t(kCells));
  best_goal_of_current_.resize(size_t(kCells));
  best_current_of_goal_.resize(size_t(kCells));
  column_best_.resize(size_t(kCells));
  candidates_.reserve(size_t(kCells));
  used_.reserve(size_t(kCells));
  residuals_.reserve(size_t(kCells));
  sorted_residuals_.reserve(size_t(kCells));
}

DenseCorrespondenceVs::DenseCorrespondenceVs(const BackboneConfig& backbone, const Intrinsics& intrinsics,
                                             const cv::Mat& goal_rgb,
                                             const DenseCorrespondenceVsOptions& options,
                                             const cv::Mat& goal_depth)
    : DenseCorrespondenceVs(make_backbone(backbone), intrinsics, goal_rgb, options, goal_depth) {}

void DenseCorrespondenceVs::match_mutual_nearest() {
  // sim (1024 current, 1024 goal) = C (1024, D) · Gᵀ; the descriptors are unit vectors, so this is the
  // cosine.
  const int64_t n = kCells, D = goal_.dim;
  gemm::gemm<float>(n, n, D, 1.f, current_.data.data(), D, 1, goal_.data.data(), 1, D, 0.f,
                    similarity_.data(), n, 1);
  // Row and column maxima in one row-major sweep (the first index wins ties, as a plain argmax would).
  std::fill(column_best_.begin(), column_best_.end(), -3.f);  // below any cosine
  for (int64_t i = 0; i < n; ++i) {
    const float* row = similarity_.data() + i * n;
    int best = 0;
    for (int64_t j = 0; j < n; ++j) {
      if (row[j] > row[best]) best = int(j);
      if (row[j] > column_best_[size_t(j)])
        column_best_[size_t(j)] = row[j], best_current_of_goal_[size_t(j)] = int(i);
    }
    best_goal_of_current_[size_t(i)] = best;
  }
  candidates_.clear();
  counts_ = {};
  for (int c = 0; c < kCells; ++c) {
    const int g = best_goal_of_current_[size_t(c)];
    if (best_current_of_goal_[size_t(g)] != c) continue;  // not mutual
    if (!goal_cell_has_depth_[size_t(g)]) continue;
    ++counts_.mutual;
    const float* row = similarity_.data() + size_t(c) * size_t(n);
    const float s = row[g];
    if (s < opt_.min_similarity) continue;
    ++counts_.similar;
    DenseCorrespondence m;
    m.goal_cell = g;
    m.current_cell = c;
    m.similarity = s;
    m.goal_px = goal_.centre(g);
    m.current_px = current_.centre(c);
    candidates_.push_back(m);
  }
}

void DenseCorrespondenceVs::refine_subcell(DenseCorrespondence& m) const {
  const int cy = m.current_cell / kGrid, cx = m.current_cell % kGrid;
  const int64_t n = kCells;
  // similarity_ row = current cell, column = goal cell.
  auto sim = [&](int y, int x) { return double(similarity_[size_t((y * kGrid + x) * n + m.goal_cell)]); };
  if (cx > 0 && cx < kGrid - 1)
    m.current_px.x += gaussian_peak(sim(cy, cx - 1), m.similarity, sim(cy, cx + 1)) * current_.cell_width();
  if (cy > 0 && cy < kGrid - 1)
    m.current_px.y += gaussian_peak(sim(cy - 1, cx), m.similarity, sim(cy + 1, cx)) * current_.cell_height();
}

bool DenseCorrespondenceVs::depth_at(const cv::Mat& depth, cv::Point2d px, double& z) {
  const double half_w = 0.5 * k_.width / kGrid, half_h = 0.5 * k_.height / kGrid;  // one cell
  const int x0 = std::max(0, int(std::ceil(px.x - half_w))),
            x1 = std::min(depth.cols - 1, int(std::floor(px.x + half_w)));
  const int y0 = std::max(0, int(std::ceil(px.y - half_h))),
            y1 = std::min(depth.rows - 1, int(std::floor(px.y + half_h)));
  if (x1 < x0 || y1 < y0) return false;
  depth_window_.clear();
  for (int y = y0; y <= y1; ++y) {
    const float* row = depth.ptr<float>(y);
    for (int x = x0; x <= x1; ++x)
      // Depth 0 / non-finite: no geometry (the background plate) or no sensor return.
      if (std::isfinite(row[x]) && row[x] >= opt_.min_depth && row[x] <= opt_.max_depth)
        depth_window_.push_back(row[x]);
  }
  const size_t total = size_t(x1 - x0 + 1) * size_t(y1 - y0 + 1);
  // A window mostly off the target (a cell across the board's outline) has no depth it can vouch for.
  if (depth_window_.empty() || double(depth_window_.size()) < opt_.min_depth_coverage * double(total))
    return false;
  auto mid = depth_window_.begin() + std::ptrdiff_t(depth_window_.size() / 2);
  std::nth_element(depth_window_.begin(), mid, depth_window_.end());
  z = *mid;
  return true;
}

Twist DenseCorrespondenceVs::weighted_least_squares() const {
  // Normal equations of the stacked (2N, 6) system: fixed-size 6×6, so nothing is allocated per step, and
  // A⁺ b with A = Lᵀ W L, b = Lᵀ W e is exactly (W^½ L)⁺ W^½ e.
  Matrix6d A = Matrix6d::Zero();
  Twist b = Twist::Zero();
  for (const DenseCorrespondence& m : used_) {
    const double x = (m.current_px.x - k_.cx) / k_.fx, y = (m.current_px.y - k_.cy) / k_.fy;
    const Eigen::Vector2d e((m.current_px.x - m.goal_px.x) / k_.fx, (m.current_px.y - m.goal_px.y) / k_.fy);
    // L at the current point with the current depth, as ViT-VS (not at s* with the goal's depth).
    const Eigen::Matrix<double, 2, 6> L = point_interaction_matrix(x, y, m.depth);
    A.noalias() += m.weight * L.transpose() * L;
    b.noalias() += m.weight * L.transpose() * e;
  }
  // Pseudo-inverse through the SVD of the symmetric A (fixed 6×6: Jacobi rotations, no allocation),
  // dropping directions the points do not observe; A's condition number is L's squared, so the cut is
  // relative to the largest singular value.
  const Eigen::JacobiSVD<Matrix6d> svd(A, Eigen::ComputeFullU | Eigen::ComputeFullV);
  const Eigen::Matrix<double, 6, 1>& values = svd.singularValues();
  const double cut = 1e-12 * values[0];
  Twist u = Twist::Zero();
  for (int i = 0; i < 6; ++i)
    if (values[i] > cut) u += svd.matrixV().col(i) * (svd.matrixU().col(i).dot(b) / values[i]);
  return u;
}

CameraVelocityStep DenseCorrespondenceVs::step(const cv::Mat& current_rgb, const cv::Mat& current_depth) {
  check_image(current_rgb, CV_8UC3, k_, "current RGB image");
  check_image(current_depth, CV_32F, k_, "current depth image");
  CameraVelocityStep out;
  used_.clear();
  describe_frame(*backbone_, current_rgb, current_, resize_scratch_);
  if (current_.dim != goal_.dim)
    throw std::logic_error("DenseCorrespondenceVs: the backbone changed its descriptor length from " +
                           std::to_string(goal_.dim) + " to " + std::to_string(current_.dim));
  match_mutual_nearest();

  for (DenseCorrespondence& m : candidates_) {
    if (opt_.subcell) refine_subcell(m);
    if (!depth_at(current_depth, m.current_px, m.depth)) continue;
    used_.push_back(m);
  }
  counts_.with_depth = int(used_.size());
  if (opt_.max_correspondences > 0 && int(used_.size()) > opt_.max_correspondences) {
    // The most similar first; ties by cell index so the cut is deterministic.
    std::partial_sort(used_.begin(), used_.begin() + opt_.max_correspondences, used_.end(),
                      [](const DenseCorrespondence& a, const DenseCorrespondence& b) {
                        return a.similarity != b.similarity ? a.similarity > b.similarity
                                                            : a.current_cell < b.current_cell;
                      });
    used_.resize(size_t(opt_.max_correspondences));
  }
  counts_.used = int(used_.size());
  if (counts_.used < opt_.min_correspondences) {
    out.why = std::to_string(counts_.used) + " correspondences survived (" + std::to_string(counts_.mutual) +
              " mutual, " + std::to_string(counts_.similar) + " similar enough, " +
              std::to_string(counts_.with_depth) + " with valid depth), the law needs " +
              std::to_string(opt_.min_correspondences) + ".";
    return out;
  }

  double squared_error = 0;
  for (const DenseCorrespondence& m : used_) {
    const double ex = (m.current_px.x - m.goal_px.x) / k_.fx, ey = (m.current_px.y - m.goal_px.y) / k_.fy;
    squared_error += ex * ex + ey * ey;
  }
  out.feature_error = std::sqrt(squared_error);

  Twist u = weighted_least_squares();
  for (int it = 0; it < opt_.robust_iterations; ++it) {
    residuals_.clear();
    for (const DenseCorrespondence& m : used_) {
      const double x = (m.current_px.x - k_.cx) / k_.fx, y = (m.current_px.y - k_.cy) / k_.fy;
      const Eigen::Vector2d e((m.current_px.x - m.goal_px.x) / k_.fx, (m.current_px.y - m.goal_px.y) / k_.fy);
      residuals_.push_back((point_interaction_matrix(x, y, m.depth) * u - e).norm());
    }
    sorted_residuals_ = residuals_;
    auto mid = sorted_residuals_.begin() + std::ptrdiff_t(sorted_residuals_.size() / 2);
    std::nth_element(sorted_residuals_.begin(), mid, sorted_residuals_.end());
    // Residual norms of 2-vectors: their median is about 1.18 σ for Gaussian components.
    const double sigma = *mid / 1.1774;
    if (!(sigma > 1e-12)) break;  // the points agree (to rounding): nothing to down-weight
    if (opt_.robust_weight == DenseCorrespondenceVsOptions::RobustWeight::kHuber) {
      const double threshold = opt_.huber_k * sigma;
      for (size_t i = 0; i < used_.size(); ++i)
        used_[i].weight = residuals_[i] <= threshold ? 1.0 : threshold / residuals_[i];
    } else {
      const double cutoff = opt_.tukey_c * sigma;
      for (size_t i = 0; i < used_.size(); ++i) {
        const double q = residuals_[i] / cutoff;
        used_[i].weight = q < 1 ? (1 - q * q) * (1 - q * q) : 0.0;
      }
    }
    u = weighted_least_squares();
  }
  out.camera_velocity = -opt_.gain * u;
  out.ok = out.camera_velocity.allFinite();
  if (!out.ok) out.why = "the least-squares twist is not finite.";
  return out;
}

}  // namespace wm::deploy
