#include "data/label_eval.h"

#include <algorithm>
#include <cmath>
#include <iomanip>
#include <numeric>
#include <sstream>
#include <stdexcept>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "deploy/perception/servo_coordinate.h"

namespace wm::data {
namespace {

std::vector<double> ranks(const std::vector<double>& v) {
  std::vector<size_t> idx(v.size());
  std::iota(idx.begin(), idx.end(), size_t(0));
  std::sort(idx.begin(), idx.end(), [&](size_t a, size_t b) { return v[a] < v[b]; });
  std::vector<double> r(v.size());
  for (size_t i = 0; i < idx.size();) {
    size_t j = i;
    while (j + 1 < idx.size() && v[idx[j + 1]] == v[idx[i]]) ++j;
    for (size_t k = i; k <= j; ++k) r[idx[k]] = 0.5 * double(i + j);
    i = j + 1;
  }
  return r;
}

double quantile(std::vector<double> v, double q) {
  if (v.empty()) return std::nan("");
  std::sort(v.begin(), v.end());
  const double pos = q * double(v.size() - 1);
  const size_t lo = size_t(std::floor(pos)), hi = std::min(v.size() - 1, lo + 1);
  return v[lo] + (pos - double(lo)) * (v[hi] - v[lo]);
}

std::vector<cv::Point2d> corners(const std::array<double, 8>& c) {
  return {{c[0], c[1]}, {c[2], c[3]}, {c[4], c[5]}, {c[6], c[7]}};
}

}  // namespace

double spearman(const std::vector<double>& a, const std::vector<double>& b) {
  if (a.size() != b.size()) throw std::invalid_argument("spearman: inputs differ in length");
  if (a.size() < 3) return std::nan("");
  const std::vector<double> ra = ranks(a), rb = ranks(b);
  const double n = double(a.size()), mean = (n - 1) / 2;
  double sab = 0, saa = 0, sbb = 0;
  for (size_t i = 0; i < ra.size(); ++i) {
    sab += (ra[i] - mean) * (rb[i] - mean);
    saa += (ra[i] - mean) * (ra[i] - mean);
    sbb += (rb[i] - mean) * (rb[i] - mean);
  }
  return saa > 0 && sbb > 0 ? sab / std::sqrt(saa * sbb) : std::nan("");
}

LabelAccuracy evaluate_labels(const FeatureDatasetReader& features, const RawDatasetReader& raw,
                              const std::vector<int64_t>& trajectories,
                              const std::function<void(int64_t, int64_t)>& progress) {
  const FeatureInfo& info = features.info();
  if (!info.has_sigma)
    throw std::runtime_error("evaluate_labels: the feature file has no σ (labeling unfinished)");
  if (info.planned != raw.size())
    throw std::runtime_error("evaluate_labels: the feature file was made from " +
                             std::to_string(info.planned) + " trajectories, " + raw.path() + " has " +
                             std::to_string(raw.size()));
  deploy::Intrinsics K;
  K.fx = info.intrinsics[0], K.fy = info.intrinsics[1], K.cx = info.intrinsics[2], K.cy = info.intrinsics[3];
  const deploy::ServoVector sigma{info.sigma[0], info.sigma[1], info.sigma[2], info.sigma[3]};
  LabelAccuracy acc;
  std::array<std::vector<double>, 4> err;
  double rho_sum = 0, iou_sum = 0;
  int64_t done = 0;
  for (int64_t index : trajectories) {
    if (index < 0 || index >= features.size())
      throw std::out_of_range("evaluate_labels: trajectory " + std::to_string(index) +
                              " is not in the feature file");
    const FeatureTrajectory f = features.read(index, false);
    ReadOptions opt;
    opt.images = false;
    opt.ground_truth = true;  // evaluation: the reference, never a label
    const TrajectoryRecord r = raw.read(index, opt);
    if (!r.ground_truth)
      throw std::runtime_error(raw.path() + ": trajectory " + std::to_string(index) + " has no ground truth");
    const GroundTruth& gt = *r.ground_truth;
    if (int64_t(gt.tag_corners.size()) != f.frames)
      throw std::runtime_error("evaluate_labels: trajectory " + std::to_string(index) + " has " +
                               std::to_string(gt.tag_corners.size()) + " raw frames, the features " +
                               std::to_string(f.frames));
    const std::vector<cv::Point2d> goal = corners(gt.goal_tag_corners);
    const cv::Point2d ref(f.goal_reference[0], f.goal_reference[1]);
    cv::Mat goal_mask = cv::imdecode(f.goal_mask_png, cv::IMREAD_GRAYSCALE);
    std::vector<double> d, etag;
    for (int64_t t = 0; t < f.frames; ++t) {
      ++acc.frames;
      // Tracking IoU over every frame whose rendered mask shows the target.
      const cv::Mat& truth = gt.masks[size_t(t)];
      if (cv::countNonZero(truth) > 0) {
        cv::Mat tracked;
        if (f.valid[size_t(t)]) {
          cv::Matx33d H;
          for (int k = 0; k < 9; ++k) H.val[k] = f.warp[size_t(t)][size_t(k)];
          cv::warpPerspective(goal_mask, tracked, cv::Mat(H), truth.size(), cv::INTER_NEAREST,
                              cv::BORDER_CONSTANT, 0);
        } else {
          tracked = cv::Mat(truth.size(), CV_8U, cv::Scalar(255));
        }
        const double inter = cv::countNonZero(tracked & truth), uni = cv::countNonZero(tracked | truth);
        iou_sum += uni > 0 ? inter / uni : 0.0;
        ++acc.iou_frames;
      }
      const auto& c = gt.tag_corners[size_t(t)];
      if (std::any_of(c.begin(), c.end(), [](double v) { return std::isnan(v); })) continue;
      ++acc.frames_in_view;
      if (!f.valid[size_t(t)]) continue;
      ++acc.valid_in_view;
      const std::vector<cv::Point2d> cur = corners(c);
      const deploy::ServoVector ref_e = deploy::servo_vector(deploy::fit_similarity(goal, cur), ref, K);
      const auto& e = f.e[size_t(t)];
      for (int k = 0; k < 3; ++k) err[size_t(k)].push_back(std::abs(e[size_t(k)] - ref_e[size_t(k)]));
      err[3].push_back(std::abs(std::remainder(e[3] - ref_e[3], 2 * M_PI)) * 180.0 / M_PI);
      double s = 0;
      for (int k = 0; k < 4; ++k) {
        const double du = (cur[size_t(k)].x - goal[size_t(k)].x) / K.fx,
                     dv = (cur[size_t(k)].y - goal[size_t(k)].y) / K.fy;
        s += du * du + dv * dv;
      }
      etag.push_back(std::sqrt(s));
      d.push_back(deploy::servo_distance({e[0], e[1], e[2], e[3]}, sigma));
    }
    const double rho = spearman(d, etag);
    if (d.size() >= 5 && std::isfinite(rho)) rho_sum += rho, ++acc.spearman_trajectories;
    ++acc.trajectories;
    if (progress) progress(++done, int64_t(trajectories.size()));
  }
  acc.valid_fraction = acc.frames_in_view ? double(acc.valid_in_view) / double(acc.frames_in_view) : 0.0;
  for (int k = 0; k < 4; ++k) {
    acc.median_abs_error[size_t(k)] = quantile(err[size_t(k)], 0.5);
    acc.p90_abs_error[size_t(k)] = quantile(err[size_t(k)], 0.9);
  }
  acc.mean_spearman = acc.spearman_trajectories ? rho_sum / double(acc.spearman_trajectories) : std::nan("");
  acc.mean_iou = acc.iou_frames ? iou_sum / double(acc.iou_frames) : std::nan("");
  return acc;
}

bool meets(const LabelAccuracy& a, const AccuracyTargets& t) {
  return a.valid_fraction >= t.valid_fraction && a.median_abs_error[0] <= t.median_xy &&
         a.median_abs_error[1] <= t.median_xy && a.median_abs_error[2] <= t.median_log_scale &&
         a.median_abs_error[3] <= t.median_theta_deg && a.mean_spearman >= t.spearman && a.mean_iou >= t.iou;
}

std::string label_accuracy_markdown(const std::vector<std::pair<std::string, LabelAccuracy>>& rows,
                                    const AccuracyTargets& t) {
  std::ostringstream s;
  s.setf(std::ios::fixed);
  s << "| split | traj | frames | tag in view | valid | median |Δx| | median |Δy| | median |Δlog s| | median "
       "|Δθ| ° | "
       "p90 |Δx| | p90 |Δθ| ° | Spearman ρ | IoU | meets targets |\n";
  s << "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|\n";
  s << "| target | | | | ≥ " << std::setprecision(0) << t.valid_fraction * 100 << " % | ≤ "
    << std::setprecision(2) << t.median_xy << " | ≤ " << t.median_xy << " | ≤ " << t.median_log_scale
    << " | ≤ " << std::setprecision(1) << t.median_theta_deg << " | | | ≥ " << std::setprecision(2)
    << t.spearman << " | ≥ " << t.iou << " | |\n";
  for (const auto& [name, a] : rows) {
    s << "| " << name << " | " << a.trajectories << " | " << a.frames << " | " << a.frames_in_view << " | "
      << std::setprecision(1) << a.valid_fraction * 100 << " % | " << std::setprecision(4)
      << a.median_abs_error[0] << " | " << a.median_abs_error[1] << " | " << a.median_abs_error[2] << " | "
      << std::setprecision(2) << a.median_abs_error[3] << " | " << std::setprecision(4) << a.p90_abs_error[0]
      << " | " << std::setprecision(2) << a.p90_abs_error[3] << " | " << std::setprecision(3)
      << a.mean_spearman << " | " << a.mean_iou << " | " << (meets(a, t) ? "yes" : "no") << " |\n";
  }
  return s.str();
}

nlohmann::json label_accuracy_json(const std::vector<std::pair<std::string, LabelAccuracy>>& rows) {
  nlohmann::json out = nlohmann::json::object();
  for (const auto& [name, a] : rows) {
    out[name] = {{"trajectories", a.trajectories},
                 {"frames", a.frames},
                 {"frames_tag_in_view", a.frames_in_view},
                 {"valid_fraction", a.valid_fraction},
                 {"median_abs_error",
                  {{"dx", a.median_abs_error[0]},
                   {"dy", a.median_abs_error[1]},
                   {"dlog_s", a.median_abs_error[2]},
                   {"dtheta_deg", a.median_abs_error[3]}}},
                 {"p90_abs_error",
                  {{"dx", a.p90_abs_error[0]},
                   {"dy", a.p90_abs_error[1]},
                   {"dlog_s", a.p90_abs_error[2]},
                   {"dtheta_deg", a.p90_abs_error[3]}}},
                 {"mean_spearman", a.mean_spearman},
                 {"spearman_trajectories", a.spearman_trajectories},
                 {"mean_iou", a.mean_iou},
                 {"meets_targets", meets(a)}};
  }
  return out;
}

}  // namespace wm::data
