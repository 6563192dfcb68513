#include "deploy/perception/servo_coordinate.h"

#include <cmath>
#include <complex>
#include <stdexcept>

#include <opencv2/calib3d.hpp>

#include "core/gemm.h"

namespace wm::deploy {
namespace {

std::vector<int> cells_of(const std::vector<uint8_t>& region, const char* which) {
  if (region.size() != size_t(kCells))
    throw std::invalid_argument(std::string("mutual_matches: ") + which + " region has " +
                                std::to_string(region.size()) + " cells, expected 1024 (32×32)");
  std::vector<int> cells;
  for (int c = 0; c < kCells; ++c)
    if (region[size_t(c)]) cells.push_back(c);
  return cells;
}

// (cells, dim) rows of the grid's descriptors.
std::vector<float> gather(const DescriptorGrid& grid, const std::vector<int>& cells) {
  std::vector<float> m(cells.size() * size_t(grid.dim));
  for (size_t i = 0; i < cells.size(); ++i)
    std::copy_n(grid.cell(cells[i]), grid.dim, m.data() + i * size_t(grid.dim));
  return m;
}

float dot(const DescriptorGrid& a, int ca, const DescriptorGrid& b, int cb) {
  const float *x = a.cell(ca), *y = b.cell(cb);
  float acc = 0;
  for (int k = 0; k < a.dim; ++k) acc += x[k] * y[k];
  return acc;
}

// Peak offset, in [−0.5, 0.5], of a Gaussian through (−1, l), (0, c), (1, r): a parabola through the logs.
// Similarity falls off like a Gaussian of the shift, and a parabola through the raw values would pull
// every sub-cell offset toward zero.
double parabola_peak(double l, double c, double r) {
  const double eps = 1e-3;
  l = std::log(std::max(l, eps)), c = std::log(std::max(c, eps)), r = std::log(std::max(r, eps));
  double denom = l - 2 * c + r;
  if (denom >= 0) return 0;  // not a maximum
  return std::clamp(0.5 * (l - r) / denom, -0.5, 0.5);
}

}  // namespace

std::vector<Match> mutual_matches(const DescriptorGrid& goal, const std::vector<uint8_t>& goal_region,
                                  const DescriptorGrid& current, const std::vector<uint8_t>& current_region,
                                  const MatchOptions& options, const cv::Matx33d& predicted) {
  if (goal.dim != current.dim || goal.dim <= 0)
    throw std::invalid_argument("mutual_matches: descriptor dims differ (goal " + std::to_string(goal.dim) +
                                ", current " + std::to_string(current.dim) + ")");
  const std::vector<int> gc = cells_of(goal_region, "goal"), cc = cells_of(current_region, "current");
  std::vector<Match> out;
  if (gc.empty() || cc.empty()) return out;
  // sim (ng, nc) = G (ng, D) · C (nc, D)ᵀ; descriptors are unit vectors, so this is the cosine.
  const int64_t ng = int64_t(gc.size()), nc = int64_t(cc.size()), D = goal.dim;
  const std::vector<float> G = gather(goal, gc), Cm = gather(current, cc);
  std::vector<float> S(size_t(ng * nc));
  gemm::gemm<float>(ng, nc, D, 1.f, G.data(), D, 1, Cm.data(), 1, D, 0.f, S.data(), nc, 1);
  if (options.max_offset_cells >= 0) {
    const double gate_x = options.max_offset_cells * current.cell_width(),
                 gate_y = options.max_offset_cells * current.cell_height();
    std::vector<float> cx(static_cast<size_t>(nc)), cy(static_cast<size_t>(nc));
    for (int64_t j = 0; j < nc; ++j) {
      const cv::Point2d c = current.centre(cc[size_t(j)]);
      cx[size_t(j)] = float(c.x), cy[size_t(j)] = float(c.y);
    }
    for (int64_t i = 0; i < ng; ++i) {
      const cv::Point2d g = goal.centre(gc[size_t(i)]);
      const cv::Vec3d p = predicted * cv::Vec3d(g.x, g.y, 1.0);
      const float px = float(p[0] / p[2]), py = float(p[1] / p[2]), gx = float(gate_x), gy = float(gate_y);
      float* row = S.data() + i * nc;
      for (int64_t j = 0; j < nc; ++j)
        if (std::abs(cx[size_t(j)] - px) > gx || std::abs(cy[size_t(j)] - py) > gy)
          row[j] = -2.f;  // below any cosine
    }
  }
  auto sim = [&](int64_t i, int64_t j) { return S[size_t(i * nc + j)]; };
  std::vector<int64_t> best_c(static_cast<size_t>(ng), 0), best_g(static_cast<size_t>(nc), 0);
  // Row and column maxima in one row-major sweep (first index wins ties, as a plain argmax would).
  std::vector<float> col_best(static_cast<size_t>(nc), -3.f);
  for (int64_t i = 0; i < ng; ++i) {
    const float* row = S.data() + i * nc;
    float rb = row[0];
    for (int64_t j = 0; j < nc; ++j) {
      if (row[j] > rb) rb = row[j], best_c[size_t(i)] = j;
      if (row[j] > col_best[size_t(j)]) col_best[size_t(j)] = row[j], best_g[size_t(j)] = i;
    }
  }

  for (int64_t i = 0; i < ng; ++i) {
    const int64_t j = best_c[size_t(i)];
    if (best_g[size_t(j)] != i) continue;  // not mutual
    const float s = sim(i, j);
    if (s < options.min_similarity) continue;
    const int c = cc[size_t(j)], cy = c / kGrid, cx = c % kGrid;
    float rival = -1;
    for (int64_t k = 0; k < nc; ++k) {
      const int o = cc[size_t(k)];
      if (std::abs(o / kGrid - cy) <= options.neighbourhood &&
          std::abs(o % kGrid - cx) <= options.neighbourhood)
        continue;
      rival = std::max(rival, sim(i, k));
    }
    if (s - rival < options.min_margin) continue;

    Match m;
    m.goal_cell = gc[size_t(i)];
    m.current_cell = c;
    m.similarity = s;
    m.goal_px = goal.centre(m.goal_cell);
    m.current_px = current.centre(c);
    if (options.subcell) {
      auto at = [&](int y, int x) { return double(dot(goal, m.goal_cell, current, y * kGrid + x)); };
      if (cx > 0 && cx < kGrid - 1)
        m.current_px.x += parabola_peak(at(cy, cx - 1), s, at(cy, cx + 1)) * current.cell_width();
      if (cy > 0 && cy < kGrid - 1)
        m.current_px.y += parabola_peak(at(cy - 1, cx), s, at(cy + 1, cx)) * current.cell_height();
    }
    out.push_back(m);
  }
  return out;
}

cv::Matx23d fit_similarity(const std::vector<cv::Point2d>& from, const std::vector<cv::Point2d>& to) {
  if (from.size() != to.size() || from.size() < 2)
    throw std::invalid_argument("fit_similarity: need two equally long point lists of at least 2 points");
  using C = std::complex<double>;
  C mf = 0, mt = 0;
  for (size_t i = 0; i < from.size(); ++i) mf += C(from[i].x, from[i].y), mt += C(to[i].x, to[i].y);
  mf /= double(from.size());
  mt /= double(to.size());
  C num = 0;
  double den = 0;
  for (size_t i = 0; i < from.size(); ++i) {
    C a = C(from[i].x, from[i].y) - mf, b = C(to[i].x, to[i].y) - mt;
    num += b * std::conj(a);
    den += std::norm(a);
  }
  if (!(den > 0)) throw std::invalid_argument("fit_similarity: the source points coincide");
  const C a = num / den, t = mt - a * mf;
  return {a.real(), -a.imag(), t.real(), a.imag(), a.real(), t.imag()};
}

SimilarityEstimate estimate_similarity(const std::vector<Match>& matches, double cell_px,
                                       const SimilarityOptions& options) {
  SimilarityEstimate est;
  est.matches = int(matches.size());
  est.inlier_flags.assign(matches.size(), 0);
  if (int(matches.size()) < std::max(options.min_inliers, 3)) return est;
  std::vector<cv::Point2f> from, to;
  for (const Match& m : matches) from.emplace_back(m.goal_px), to.emplace_back(m.current_px);
  cv::Mat inliers;
  cv::Mat A =
      cv::estimateAffinePartial2D(from, to, inliers, cv::RANSAC, options.ransac_threshold_cells * cell_px,
                                  size_t(options.max_iterations), 0.995, 10);
  if (A.empty()) return est;
  std::vector<cv::Point2d> fi, ti;
  for (size_t i = 0; i < matches.size(); ++i)
    if (inliers.at<uint8_t>(int(i))) {
      est.inlier_flags[i] = 1;
      fi.push_back(matches[i].goal_px);
      ti.push_back(matches[i].current_px);
    }
  est.inliers = int(fi.size());
  if (est.inliers < std::max(options.min_inliers, 2)) return est;
  est.goal_to_current = fit_similarity(fi, ti);
  const double log_s = std::log(std::hypot(est.goal_to_current(0, 0), est.goal_to_current(1, 0)));
  est.valid = double(est.inliers) >= options.min_inlier_ratio * double(est.matches) &&
              std::abs(log_s) <= options.max_abs_log_scale;
  return est;
}

ServoVector servo_vector(const cv::Matx23d& A, cv::Point2d ref, const Intrinsics& k) {
  const double u = A(0, 0) * ref.x + A(0, 1) * ref.y + A(0, 2),
               v = A(1, 0) * ref.x + A(1, 1) * ref.y + A(1, 2);
  return {(u - ref.x) / k.fx, (v - ref.y) / k.fy, std::log(std::hypot(A(0, 0), A(1, 0))),
          std::atan2(A(1, 0), A(0, 0))};
}

double servo_distance(const ServoVector& e, const ServoVector& sigma) {
  double acc = 0;
  for (int i = 0; i < 4; ++i) acc += (e[size_t(i)] / sigma[size_t(i)]) * (e[size_t(i)] / sigma[size_t(i)]);
  return std::sqrt(acc / 4);
}

}  // namespace wm::deploy
