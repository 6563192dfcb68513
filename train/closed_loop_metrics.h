#pragma once
// Closed-loop evaluation metrics of servoing trials (SPEC §8, paper §IV, Table II): per-trial metrics from
// the external evaluator's per-frame errors (train/tag_errors.h), their aggregation over a method's trials,
// and the JSON / Markdown outputs. These belong to the external evaluator: the controller never sees them.
//
// Interpretation of the definitions the paper leaves open:
//  - frame 0 is the initial frame and must have corners; E_corner(0) > 0 is the reference of the 10 % region.
//    converged: min_t E_corner(t) ≤ 0.1·E_corner(0); retained: the final VALID frame T (last frame with
//    corners, which the stopping supervisor makes the trial's end) satisfies the same inequality. Retained
//    implies converged.
//  - best step t★ = argmin E_corner over valid frames, the EARLIEST on ties; the best translation and
//    rotation are the tag pose errors AT t★ (not their own minima), as "best-observed frame" reads.
//  - rebound (E_corner(T) − E_best)/E_best is computed for every trial (undefined when E_best = 0) and
//    aggregated over retained trials only, as the paper reports it.
//  - post-minimum sign statistics use E_corner (paper §IV-A writes E_corner(t) ≤ E_corner(t−1)). The steps
//    are t = t★+1 … t★+50 (fewer when the recording ends earlier); a step counts only when frames t and t−1
//    both have corners, and the percentages are over the counted steps. No counted step → undefined. They
//    are averaged over every trial where they are defined (Table II gives them for every method, whatever
//    its convergence).
//  - progress consistency: the frames without corners are dropped (as are those with a non-finite d(ê)),
//    then d(ê) and E_tag are each smoothed by the same 5-frame moving average over FULL windows only, and
//    Pearson r and Spearman ρ (average ranks for ties) are taken between the smoothed series. With full
//    windows a centred and a trailing average give the same pairs (only their time labels differ), so the
//    paper's unspecified alignment does not change r or ρ; no edge-padded values bias the ends. Fewer than
//    two smoothed pairs, or a constant smoothed series → undefined. Trials without a learned signal
//    (baselines: learned_error empty) → undefined. The means are over the trials where they are defined.
//  - ± is the SAMPLE standard deviation (n − 1), the usual choice for 30 trials; it is undefined for n < 2.
//  - undefined values are std::nullopt, null in JSON and "—" in Markdown; never NaN.
#include <cstdint>
#include <optional>
#include <span>
#include <string>
#include <string_view>
#include <vector>

#include <nlohmann/json.hpp>

namespace wm::train {

constexpr double kConvergenceFraction = 0.1;  // the "10 % region" of E_corner(0)
constexpr int kPostMinimumSteps = 50;
constexpr int kProgressSmoothingFrames = 5;

// One trial's per-frame errors, all [T] (one entry per closed-loop update / frame).
struct TrialSeries {
  std::vector<double> corner_rmse_px;  // E_corner, px; NaN where the tag's corners are missing
  std::vector<double> tag_error;       // E_tag, dimensionless; finite wherever E_corner is
  std::vector<double> translation_mm;  // tag PnP translation error; finite wherever E_corner is
  std::vector<double> rotation_deg;    // tag PnP geodesic rotation error; finite wherever E_corner is
  std::vector<double> learned_error;   // the controller's d(ê_t); empty when the method has none
};

struct TrialMetrics {
  int64_t frames = 0;
  double initial_rmse_px = 0;  // E_corner(0)
  bool converged = false;
  bool retained = false;
  int64_t best_step = 0;  // t★
  double best_rmse_px = 0;
  double best_translation_mm = 0;
  double best_rotation_deg = 0;
  int64_t final_valid_step = 0;  // T
  double final_rmse_px = 0;      // E_corner(T)
  std::optional<double> rebound;
  int64_t post_minimum_steps = 0;  // counted steps after t★ (≤ 50)
  std::optional<double> non_increase_pct, strict_decrease_pct;
  std::optional<double> pearson, spearman;
};

// Throws std::invalid_argument (naming the sizes or the frame) for series of different lengths, an empty
// trial, a missing or non-positive E_corner(0), a negative E_corner, or a non-finite E_tag / pose error on
// a frame with corners.
TrialMetrics trial_metrics(const TrialSeries& series);

// Building blocks, public for tests and plots.
// Mean of every full `window`-frame run: [n] → [n − window + 1], empty when n < window.
std::vector<double> moving_average(std::span<const double> values, int window);
// Average ranks, 1-based; ties share the mean of the ranks they span.
std::vector<double> average_ranks(std::span<const double> values);
std::optional<double> pearson_correlation(std::span<const double> x, std::span<const double> y);
std::optional<double> spearman_correlation(std::span<const double> x, std::span<const double> y);

struct MeanStd {
  int64_t count = 0;
  std::optional<double> mean;  // undefined for count 0
  std::optional<double> std;   // sample std (n − 1); undefined for count < 2
};
MeanStd mean_std(std::span<const double> values);

// One method's Table II row over its N trials.
struct MethodAggregate {
  int64_t trials = 0, converged = 0, retained = 0;
  std::optional<double> convergence_pct, retention_pct;              // undefined for N = 0
  MeanStd best_rmse_px, best_translation_mm, best_rotation_deg;      // over converged trials
  MeanStd final_rmse_px, rebound;                                    // over retained trials
  MeanStd non_increase_pct, strict_decrease_pct, pearson, spearman;  // over trials where defined
};
MethodAggregate aggregate_trials(std::span<const TrialMetrics> trials);

// (initial − best)/initial·100, e.g. the zero-shot and background studies' TCP error reduction. Throws
// std::invalid_argument unless initial > 0 and both are finite.
double percent_reduction(double initial, double best);

nlohmann::json trial_json(const TrialMetrics& trial);
// {"trials", "converged", "retained", "convergence_pct", "retention_pct", and for each MeanStd field
//  {"n", "mean", "std"}}, null where undefined; "std_kind": "sample".
nlohmann::json aggregate_json(const MethodAggregate& aggregate);

// A Table II-like Markdown table: header (two lines) and one row per method.
// | Method | Conv. | Final ret. | Best RMSE (px) | Best trans. (mm) | Best rot. (°) | Rebound | Non-inc. (%)
// |
//   Strict dec. (%) | Pearson r | Spearman ρ |
std::string closed_loop_table_header();
std::string closed_loop_table_row(std::string_view method, const MethodAggregate& aggregate);

}  // namespace wm::train
