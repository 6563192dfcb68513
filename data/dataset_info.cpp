#include "data/dataset_info.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <numeric>
#include <sstream>
#include <vector>

namespace wm::data {

double corner_rmse(const std::array<double, 8>& a, const std::array<double, 8>& b) {
  double s = 0;
  for (int c = 0; c < 4; ++c) {
    double du = a[2 * c] - b[2 * c], dv = a[2 * c + 1] - b[2 * c + 1];
    s += du * du + dv * dv;
  }
  return std::sqrt(s / 4.0);
}

double translation_distance(const std::array<double, 7>& a, const std::array<double, 7>& b) {
  return std::hypot(a[0] - b[0], a[1] - b[1], a[2] - b[2]);
}

double rotation_angle(const std::array<double, 7>& a, const std::array<double, 7>& b) {
  double na = std::sqrt(a[3] * a[3] + a[4] * a[4] + a[5] * a[5] + a[6] * a[6]);
  double nb = std::sqrt(b[3] * b[3] + b[4] * b[4] + b[5] * b[5] + b[6] * b[6]);
  if (na == 0 || nb == 0) return std::nan("");
  double dot = (a[3] * b[3] + a[4] * b[4] + a[5] * b[5] + a[6] * b[6]) / (na * nb);
  // q and -q are the same rotation, hence |dot|.
  return 2.0 * std::acos(std::min(1.0, std::fabs(dot)));
}

namespace {

struct Stats {
  double min = NAN, median = NAN, mean = NAN, max = NAN;
  size_t n = 0;
};
Stats stats(std::vector<double> v) {
  Stats s;
  v.erase(std::remove_if(v.begin(), v.end(), [](double x) { return !std::isfinite(x); }), v.end());
  s.n = v.size();
  if (v.empty()) return s;
  std::sort(v.begin(), v.end());
  s.min = v.front(), s.max = v.back();
  s.median = v.size() % 2 ? v[v.size() / 2] : 0.5 * (v[v.size() / 2 - 1] + v[v.size() / 2]);
  s.mean = std::accumulate(v.begin(), v.end(), 0.0) / double(v.size());
  return s;
}

std::string fmt(double x, int digits) {
  if (!std::isfinite(x)) return "–";
  char buf[64];
  std::snprintf(buf, sizeof buf, "%.*f", digits, x);
  return buf;
}

}  // namespace

std::string dataset_summary(const RawDatasetReader& reader) {
  const DatasetInfo& info = reader.info();
  const int64_t n = reader.size();
  std::vector<double> frames, seconds, rmse, trans_mm, rot_deg;
  int64_t total_frames = 0, with_gt = 0;
  ReadOptions meta;
  meta.images = false;
  meta.ground_truth = true;
  meta.ground_truth_images = false;
  for (int64_t i = 0; i < n; ++i) {
    TrajectoryRecord r = reader.read(i, meta);
    const int64_t T = int64_t(r.t.size());
    total_frames += T;
    frames.push_back(double(T));
    seconds.push_back(T ? r.t.back() - r.t.front() : 0.0);
    if (r.ground_truth) {
      const GroundTruth& g = *r.ground_truth;
      ++with_gt;
      rmse.push_back(corner_rmse(g.initial_tag_corners, g.goal_tag_corners));
      trans_mm.push_back(1000.0 * translation_distance(g.initial_tcp_pose, g.goal_tcp_pose));
      rot_deg.push_back(rotation_angle(g.initial_tcp_pose, g.goal_tcp_pose) * 180.0 / M_PI);
    }
  }

  std::ostringstream o;
  o << "# Raw dataset `" << reader.path() << "`\n\n";
  o << "| | |\n|---|---|\n";
  o << "| format | " << info.format << " v" << info.version << " |\n";
  o << "| source | " << info.source << " |\n";
  o << "| trajectories | " << n << " (planned " << info.planned << ") |\n";
  o << "| frames | " << total_frames << " |\n";
  o << "| frame rate | " << fmt(info.frame_rate, 2) << " Hz |\n";
  o << "| JPEG quality | " << info.jpeg_quality << " |\n";
  o << "| ground truth | " << with_gt << " of " << n << " trajectories |\n\n";

  o << "## Split (seed " << info.split.seed << ")\n\n| train | val | test |\n|---|---|---|\n";
  o << "| " << info.split.train.size() << " | " << info.split.val.size() << " | " << info.split.test.size()
    << " |\n\n";

  Stats f = stats(frames), s = stats(seconds);
  o << "## Trajectory length\n\n| | min | median | mean | max |\n|---|---|---|---|---|\n";
  o << "| frames | " << fmt(f.min, 0) << " | " << fmt(f.median, 1) << " | " << fmt(f.mean, 1) << " | "
    << fmt(f.max, 0) << " |\n";
  o << "| seconds (first to last frame) | " << fmt(s.min, 2) << " | " << fmt(s.median, 2) << " | "
    << fmt(s.mean, 2) << " | " << fmt(s.max, 2) << " |\n";

  if (with_gt > 0) {
    Stats c = stats(rmse), t = stats(trans_mm), r = stats(rot_deg);
    o << "\n## Initial displacement (initial vs goal endpoint, ground truth, " << with_gt
      << " trajectories)\n\n";
    o << "| | min | median | max | paper test range |\n|---|---|---|---|---|\n";
    o << "| corner RMSE (px) | " << fmt(c.min, 1) << " | " << fmt(c.median, 1) << " | " << fmt(c.max, 1)
      << " | ≈ 400–500 |\n";
    o << "| TCP translation (mm) | " << fmt(t.min, 1) << " | " << fmt(t.median, 1) << " | " << fmt(t.max, 1)
      << " | 300–400 |\n";
    o << "| TCP rotation (deg) | " << fmt(r.min, 1) << " | " << fmt(r.median, 1) << " | " << fmt(r.max, 1)
      << " | 19–61 |\n";
    if (c.n < size_t(with_gt))
      o << "\n"
        << (with_gt - int64_t(c.n))
        << (with_gt - int64_t(c.n) == 1 ? " trajectory has" : " trajectories have")
        << " an endpoint tag out of view (NaN ground-truth corners); the corner RMSE row leaves them out.\n";
  }
  return o.str();
}

}  // namespace wm::data
