#include "train/closed_loop_metrics.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <numeric>
#include <stdexcept>

namespace wm::train {

namespace {

std::string frame_error(const char* what, int64_t frame, double value) {
  return std::string("trial_metrics: frame ") + std::to_string(frame) + " has corners but " + what + " " +
         std::to_string(value);
}

void check_series(const TrialSeries& s) {
  const size_t n = s.corner_rmse_px.size();
  auto same_length = [&](const std::vector<double>& v, const char* name) {
    if (v.size() != n)
      throw std::invalid_argument(std::string("trial_metrics: corner_rmse_px has ") + std::to_string(n) +
                                  " frames but " + name + " has " + std::to_string(v.size()));
  };
  same_length(s.tag_error, "tag_error");
  same_length(s.translation_mm, "translation_mm");
  same_length(s.rotation_deg, "rotation_deg");
  if (!s.learned_error.empty()) same_length(s.learned_error, "learned_error");
  if (n == 0) throw std::invalid_argument("trial_metrics: the trial has no frames");
  if (!(s.corner_rmse_px[0] > 0))
    throw std::invalid_argument("trial_metrics: E_corner(0) is " + std::to_string(s.corner_rmse_px[0]) +
                                "; the initial frame must have corners and a positive error");
  for (size_t t = 0; t < n; ++t) {
    const double e = s.corner_rmse_px[t];
    if (std::isnan(e)) continue;
    if (!(std::isfinite(e) && e >= 0)) throw std::invalid_argument(frame_error("E_corner", t, e));
    if (!std::isfinite(s.tag_error[t])) throw std::invalid_argument(frame_error("E_tag", t, s.tag_error[t]));
    if (!std::isfinite(s.translation_mm[t]))
      throw std::invalid_argument(frame_error("translation_mm", t, s.translation_mm[t]));
    if (!std::isfinite(s.rotation_deg[t]))
      throw std::invalid_argument(frame_error("rotation_deg", t, s.rotation_deg[t]));
  }
}

void post_minimum_signs(const std::vector<double>& e, TrialMetrics& m) {
  const size_t end = std::min(e.size(), size_t(m.best_step) + 1 + kPostMinimumSteps);
  int64_t non_increase = 0, strict_decrease = 0;
  for (size_t t = size_t(m.best_step) + 1; t < end; ++t) {
    if (std::isnan(e[t]) || std::isnan(e[t - 1])) continue;
    ++m.post_minimum_steps;
    non_increase += e[t] <= e[t - 1];
    strict_decrease += e[t] < e[t - 1];
  }
  if (m.post_minimum_steps == 0) return;
  m.non_increase_pct = 100.0 * double(non_increase) / double(m.post_minimum_steps);
  m.strict_decrease_pct = 100.0 * double(strict_decrease) / double(m.post_minimum_steps);
}

void progress_consistency(const TrialSeries& s, TrialMetrics& m) {
  if (s.learned_error.empty()) return;
  std::vector<double> learned, tag;
  for (size_t t = 0; t < s.corner_rmse_px.size(); ++t) {
    if (std::isnan(s.corner_rmse_px[t]) || !std::isfinite(s.learned_error[t])) continue;
    learned.push_back(s.learned_error[t]);
    tag.push_back(s.tag_error[t]);
  }
  const std::vector<double> learned_smooth = moving_average(learned, kProgressSmoothingFrames);
  const std::vector<double> tag_smooth = moving_average(tag, kProgressSmoothingFrames);
  m.pearson = pearson_correlation(learned_smooth, tag_smooth);
  m.spearman = spearman_correlation(learned_smooth, tag_smooth);
}

}  // namespace

TrialMetrics trial_metrics(const TrialSeries& s) {
  check_series(s);
  const std::vector<double>& e = s.corner_rmse_px;
  TrialMetrics m;
  m.frames = int64_t(e.size());
  m.initial_rmse_px = e[0];
  for (size_t t = 0; t < e.size(); ++t) {
    if (std::isnan(e[t])) continue;
    if (e[t] < e[m.best_step]) m.best_step = int64_t(t);  // strict: the earliest minimum wins ties
    m.final_valid_step = int64_t(t);
  }
  m.best_rmse_px = e[m.best_step];
  m.best_translation_mm = s.translation_mm[m.best_step];
  m.best_rotation_deg = s.rotation_deg[m.best_step];
  m.final_rmse_px = e[m.final_valid_step];
  const double region = kConvergenceFraction * m.initial_rmse_px;
  m.converged = m.best_rmse_px <= region;
  m.retained = m.final_rmse_px <= region;
  if (m.best_rmse_px > 0) m.rebound = (m.final_rmse_px - m.best_rmse_px) / m.best_rmse_px;
  post_minimum_signs(e, m);
  progress_consistency(s, m);
  return m;
}

std::vector<double> moving_average(std::span<const double> values, int window) {
  if (window < 1) throw std::invalid_argument("moving_average: window " + std::to_string(window) + " < 1");
  if (values.size() < size_t(window)) return {};
  std::vector<double> out(values.size() - size_t(window) + 1);
  // Each window summed afresh: a running sum would drift by rounding on long trials.
  for (size_t i = 0; i < out.size(); ++i)
    out[i] = std::accumulate(values.begin() + i, values.begin() + i + window, 0.0) / window;
  return out;
}

std::vector<double> average_ranks(std::span<const double> values) {
  std::vector<size_t> order(values.size());
  std::iota(order.begin(), order.end(), size_t(0));
  std::stable_sort(order.begin(), order.end(), [&](size_t a, size_t b) { return values[a] < values[b]; });
  std::vector<double> ranks(values.size());
  for (size_t i = 0; i < order.size();) {
    size_t j = i;
    while (j + 1 < order.size() && values[order[j + 1]] == values[order[i]]) ++j;
    const double shared = (double(i) + double(j)) / 2 + 1;  // mean of the 1-based ranks i+1 … j+1
    for (size_t k = i; k <= j; ++k) ranks[order[k]] = shared;
    i = j + 1;
  }
  return ranks;
}

std::optional<double> pearson_correlation(std::span<const double> x, std::span<const double> y) {
  if (x.size() != y.size())
    throw std::invalid_argument("pearson_correlation: x has " + std::to_string(x.size()) +
                                " values but y has " + std::to_string(y.size()));
  if (x.size() < 2) return std::nullopt;
  const double n = double(x.size());
  const double mean_x = std::accumulate(x.begin(), x.end(), 0.0) / n;
  const double mean_y = std::accumulate(y.begin(), y.end(), 0.0) / n;
  double sxy = 0, sxx = 0, syy = 0;
  for (size_t i = 0; i < x.size(); ++i) {
    const double dx = x[i] - mean_x, dy = y[i] - mean_y;
    sxy += dx * dy;
    sxx += dx * dx;
    syy += dy * dy;
  }
  if (sxx == 0 || syy == 0) return std::nullopt;
  return std::clamp(sxy / std::sqrt(sxx * syy), -1.0, 1.0);
}

std::optional<double> spearman_correlation(std::span<const double> x, std::span<const double> y) {
  if (x.size() != y.size())
    throw std::invalid_argument("spearman_correlation: x has " + std::to_string(x.size()) +
                                " values but y has " + std::to_string(y.size()));
  return pearson_correlation(average_ranks(x), average_ranks(y));
}

MeanStd mean_std(std::span<const double> values) {
  MeanStd r;
  r.count = int64_t(values.size());
  if (values.empty()) return r;
  const double n = double(values.size());
  const double mean = std::accumulate(values.begin(), values.end(), 0.0) / n;
  r.mean = mean;
  if (values.size() < 2) return r;
  double ss = 0;
  for (const double v : values) ss += (v - mean) * (v - mean);
  r.std = std::sqrt(ss / (n - 1));
  return r;
}

MethodAggregate aggregate_trials(std::span<const TrialMetrics> trials) {
  MethodAggregate a;
  a.trials = int64_t(trials.size());
  std::vector<double> best_rmse, best_trans, best_rot, final_rmse, rebound, non_inc, strict_dec, pearson,
      spearman;
  for (const TrialMetrics& t : trials) {
    if (t.converged) {
      ++a.converged;
      best_rmse.push_back(t.best_rmse_px);
      best_trans.push_back(t.best_translation_mm);
      best_rot.push_back(t.best_rotation_deg);
    }
    if (t.retained) {
      ++a.retained;
      final_rmse.push_back(t.final_rmse_px);
      if (t.rebound) rebound.push_back(*t.rebound);
    }
    if (t.non_increase_pct) non_inc.push_back(*t.non_increase_pct);
    if (t.strict_decrease_pct) strict_dec.push_back(*t.strict_decrease_pct);
    if (t.pearson) pearson.push_back(*t.pearson);
    if (t.spearman) spearman.push_back(*t.spearman);
  }
  if (a.trials > 0) {
    a.convergence_pct = 100.0 * double(a.converged) / double(a.trials);
    a.retention_pct = 100.0 * double(a.retained) / double(a.trials);
  }
  a.best_rmse_px = mean_std(best_rmse);
  a.best_translation_mm = mean_std(best_trans);
  a.best_rotation_deg = mean_std(best_rot);
  a.final_rmse_px = mean_std(final_rmse);
  a.rebound = mean_std(rebound);
  a.non_increase_pct = mean_std(non_inc);
  a.strict_decrease_pct = mean_std(strict_dec);
  a.pearson = mean_std(pearson);
  a.spearman = mean_std(spearman);
  return a;
}

double percent_reduction(double initial, double best) {
  if (!(std::isfinite(initial) && initial > 0 && std::isfinite(best)))
    throw std::invalid_argument("percent_reduction: initial " + std::to_string(initial) +
                                " must be > 0 and best " + std::to_string(best) + " finite");
  return (initial - best) / initial * 100.0;
}

namespace {

// nlohmann would dump a NaN as null too, but the json object itself would still hold NaN for callers that
// read values back from it.
nlohmann::json number_or_null(std::optional<double> v) {
  if (!v || !std::isfinite(*v)) return nullptr;
  return *v;
}

nlohmann::json mean_std_json(const MeanStd& m) {
  return {{"n", m.count}, {"mean", number_or_null(m.mean)}, {"std", number_or_null(m.std)}};
}

std::string format(const char* spec, double v) {
  char buf[64];
  std::snprintf(buf, sizeof buf, spec, v);
  return buf;
}

const std::string kUndefined = "—";

std::string cell(std::optional<double> v, const char* spec) {
  return v && std::isfinite(*v) ? format(spec, *v) : kUndefined;
}

// "mean ± std"; the mean alone when one trial gives no spread.
std::string cell(const MeanStd& m, const char* spec) {
  if (!m.mean) return kUndefined;
  std::string s = format(spec, *m.mean);
  if (m.std) s += " ± " + format(spec, *m.std);
  return s;
}

}  // namespace

nlohmann::json trial_json(const TrialMetrics& t) {
  return {{"frames", t.frames},
          {"initial_rmse_px", t.initial_rmse_px},
          {"converged", t.converged},
          {"retained", t.retained},
          {"best_step", t.best_step},
          {"best_rmse_px", t.best_rmse_px},
          {"best_translation_mm", t.best_translation_mm},
          {"best_rotation_deg", t.best_rotation_deg},
          {"final_valid_step", t.final_valid_step},
          {"final_rmse_px", t.final_rmse_px},
          {"rebound", number_or_null(t.rebound)},
          {"post_minimum_steps", t.post_minimum_steps},
          {"non_increase_pct", number_or_null(t.non_increase_pct)},
          {"strict_decrease_pct", number_or_null(t.strict_decrease_pct)},
          {"pearson", number_or_null(t.pearson)},
          {"spearman", number_or_null(t.spearman)}};
}

nlohmann::json aggregate_json(const MethodAggregate& a) {
  return {{"trials", a.trials},
          {"converged", a.converged},
          {"retained", a.retained},
          {"convergence_pct", number_or_null(a.convergence_pct)},
          {"retention_pct", number_or_null(a.retention_pct)},
          {"best_rmse_px", mean_std_json(a.best_rmse_px)},
          {"best_translation_mm", mean_std_json(a.best_translation_mm)},
          {"best_rotation_deg", mean_std_json(a.best_rotation_deg)},
          {"final_rmse_px", mean_std_json(a.final_rmse_px)},
          {"rebound", mean_std_json(a.rebound)},
          {"non_increase_pct", mean_std_json(a.non_increase_pct)},
          {"strict_decrease_pct", mean_std_json(a.strict_decrease_pct)},
          {"pearson", mean_std_json(a.pearson)},
          {"spearman", mean_std_json(a.spearman)},
          {"std_kind", "sample"}};
}

std::string closed_loop_table_header() {
  return "| Method | Conv. | Final ret. | Best RMSE (px) | Best trans. (mm) | Best rot. (°) | Rebound | "
         "Non-inc. (%) | Strict dec. (%) | Pearson r | Spearman ρ |\n"
         "|---|---|---|---|---|---|---|---|---|---|---|\n";
}

std::string closed_loop_table_row(std::string_view method, const MethodAggregate& a) {
  auto pct = [](std::optional<double> v) { return v ? format("%.2f", *v) + "%" : kUndefined; };
  std::string row = "| " + std::string(method);
  for (const std::string& c :
       {pct(a.convergence_pct), pct(a.retention_pct), cell(a.best_rmse_px, "%.2f"),
        cell(a.best_translation_mm, "%.2f"), cell(a.best_rotation_deg, "%.2f"), cell(a.rebound, "%.4f"),
        cell(a.non_increase_pct.mean, "%.1f"), cell(a.strict_decrease_pct.mean, "%.1f"),
        cell(a.pearson.mean, "%.4f"), cell(a.spearman.mean, "%.4f")})
    row += " | " + c;
  return row + " |\n";
}

}  // namespace wm::train
