#pragma once
// Label accuracy against the simulator's ground truth (evaluation only: nothing here feeds a label, a
// model or a controller). The reference servo coordinate of a frame is the least-squares similarity
// between the goal's and the frame's projected AprilTag corners, read at the same goal reference point
// the labels use; E_tag is SPEC §8's corner error in normalized image units.
#include <array>
#include <cstdint>
#include <functional>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "data/feature_dataset.h"
#include "data/raw_dataset.h"

namespace wm::data {

struct LabelAccuracy {
  int64_t trajectories = 0, frames = 0;
  int64_t frames_in_view = 0, valid_in_view = 0;  // frames with all four tag corners in view; of those valid
  double valid_fraction = 0;
  std::array<double, 4> median_abs_error{}, p90_abs_error{};  // Δx, Δy (normalized), Δlog s, Δθ (deg)
  double mean_spearman = 0;                                   // per trajectory, d(e) vs E_tag, valid frames
  int64_t spearman_trajectories = 0;
  double mean_iou = 0;  // tracked mask (full frame when invalid) vs the rendered target mask
  int64_t iou_frames = 0;
};

// Over `trajectories` (indices into both files, which must describe the same recording).
LabelAccuracy evaluate_labels(const FeatureDatasetReader& features, const RawDatasetReader& raw,
                              const std::vector<int64_t>& trajectories,
                              const std::function<void(int64_t, int64_t)>& progress = {});

// Spearman rank correlation (average ranks for ties); NaN for fewer than 3 points or a constant input.
double spearman(const std::vector<double>& a, const std::vector<double>& b);

struct AccuracyTargets {  // issue 4's floors
  double valid_fraction = 0.90, median_xy = 0.01, median_log_scale = 0.03, median_theta_deg = 2.0,
         spearman = 0.95, iou = 0.80;
};

// A Markdown table, one row per named result, with the targets and a pass/fail column.
std::string label_accuracy_markdown(const std::vector<std::pair<std::string, LabelAccuracy>>& rows,
                                    const AccuracyTargets& targets = {});
nlohmann::json label_accuracy_json(const std::vector<std::pair<std::string, LabelAccuracy>>& rows);
bool meets(const LabelAccuracy& a, const AccuracyTargets& t = {});

}  // namespace wm::data
