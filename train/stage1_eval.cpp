#include "train/stage1_eval.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <numeric>
#include <sstream>

#include "core/autograd.h"
#include "data/label_eval.h"

namespace wm::train {

namespace {

const char* kComponents[4] = {"dx", "dy", "dlog_s", "dtheta"};

double rms(const float* e) {
  double s = 0;
  for (int c = 0; c < 4; ++c) s += double(e[c]) * e[c];
  return std::sqrt(s / 4);
}

struct Mae {
  std::array<double, 4> sum{};
  int64_t n = 0;
  void add(const float* pred, const float* target) {
    for (int c = 0; c < 4; ++c) sum[c] += std::abs(double(pred[c]) - target[c]);
    ++n;
  }
  nlohmann::json json() const {
    nlohmann::json j;
    double total = 0;
    for (int c = 0; c < 4; ++c) {
      j[kComponents[c]] = n ? sum[c] / double(n) : 0.0;
      total += n ? sum[c] / double(n) : 0.0;
    }
    j["mean"] = total / 4;
    return j;
  }
};

}  // namespace

std::array<float, 4> mean_label(const data::FeatureDatasetReader& reader,
                                const std::vector<int64_t>& indices) {
  const std::array<double, 4> sigma = reader.info().sigma;
  std::array<double, 4> sum{};
  int64_t n = 0;
  for (int64_t i : indices) {
    const data::FeatureTrajectory f = reader.read(i, /*with_inputs=*/false);
    for (size_t k = 0; k < f.e.size() && k < f.valid.size(); ++k)
      if (f.valid[k]) {
        for (int c = 0; c < 4; ++c) sum[c] += f.e[k][c] / sigma[c];
        ++n;
      }
  }
  std::array<float, 4> mean{};
  for (int c = 0; c < 4; ++c) mean[c] = n ? float(sum[c] / double(n)) : 0.f;
  return mean;
}

nlohmann::json evaluate_stage1(const nn::WorldModel& model, const TrajectorySet& split,
                               const std::array<float, 4>& mean, const Stage1LossConfig& loss,
                               int64_t batch) {
  NoGradGuard no_grad;
  // Per-window predictions, in window order.
  const std::vector<WindowRef> windows = split.all_windows();
  std::vector<std::array<float, 4>> e_hat_t(windows.size()), e_hat_tp1(windows.size());
  double z_sl1 = 0, z_cos = 0;
  size_t at = 0;
  for (const auto& w : ordered_batches(split, batch)) {
    const WindowBatch b = make_batch(split, w, model.cfg.history);
    const Stage1Outputs o = stage1_forward(model, b, loss);
    z_sl1 += o.l_z_smooth_l1.item() * double(b.B);
    z_cos += o.l_z_cosine.item() * double(b.B);
    const Tensor e0 = o.e_hat_t.contiguous(), e1 = o.e_hat_tp1.contiguous();
    for (int64_t s = 0; s < b.B; ++s, ++at)
      for (int c = 0; c < 4; ++c)
        e_hat_t[at][c] = e0.data<float>()[s * 4 + c], e_hat_tp1[at][c] = e1.data<float>()[s * 4 + c];
  }
  Mae cur_model, cur_mean, next_model, next_no_change, next_mean;
  int64_t sign_n = 0, sign_ok = 0, true_down = 0;
  std::vector<double> rhos;
  std::vector<double> d_hat, d_true;
  int32_t traj = -1;
  auto close_trajectory = [&]() {
    if (d_hat.size() >= 3) rhos.push_back(data::spearman(d_hat, d_true));
    d_hat.clear(), d_true.clear();
  };
  for (size_t i = 0; i < windows.size(); ++i) {
    const WindowRef w = windows[i];
    if (w.traj != traj) close_trajectory(), traj = w.traj;
    const ModelData& d = split.trajectories[w.traj];
    const float* e0 = &d.e[size_t(w.t) * 4];
    const float* e1 = &d.e[size_t(w.t + 1) * 4];
    const bool m0 = d.valid[w.t], m1 = d.valid[w.t + 1];
    if (m0) {
      cur_model.add(e_hat_t[i].data(), e0);
      cur_mean.add(mean.data(), e0);
      d_hat.push_back(rms(e_hat_t[i].data()));
      d_true.push_back(rms(e0));
    }
    if (m0 && m1) {  // the no-change baseline needs e_t: every next-error row uses the same samples
      next_model.add(e_hat_tp1[i].data(), e1);
      next_no_change.add(e0, e1);
      next_mean.add(mean.data(), e1);
      const double true_change = rms(e1) - rms(e0);
      const double predicted_change = rms(e_hat_tp1[i].data()) - rms(e_hat_t[i].data());
      if (true_change != 0) {
        ++sign_n;
        sign_ok += (predicted_change < 0) == (true_change < 0);
        true_down += true_change < 0;
      }
    }
  }
  close_trajectory();
  std::vector<double> sorted = rhos;
  std::sort(sorted.begin(), sorted.end());
  const double rho_mean =
      rhos.empty() ? 0 : std::accumulate(rhos.begin(), rhos.end(), 0.0) / double(rhos.size());
  const double rho_median = sorted.empty() ? 0 : sorted[sorted.size() / 2];
  const nlohmann::json nm = next_model.json(), nc = next_no_change.json();
  const double majority = sign_n ? double(std::max(true_down, sign_n - true_down)) / double(sign_n) : 0;
  nlohmann::json r = {
      {"trajectories", split.trajectories.size()},
      {"windows", windows.size()},
      {"latent",
       {{"smooth_l1", z_sl1 / double(windows.size())}, {"one_minus_cosine", z_cos / double(windows.size())}}},
      {"current_error_mae",
       {{"model", cur_model.json()}, {"mean", cur_mean.json()}, {"samples", cur_model.n}}},
      {"next_error_mae",
       {{"model", nm},
        {"no_change", nc},
        {"mean", next_mean.json()},
        {"samples", next_model.n},
        {"improvement_over_no_change",
         double(nc["mean"]) > 0 ? 1.0 - double(nm["mean"]) / double(nc["mean"]) : 0.0}}},
      {"progress_spearman",
       {{"mean", rho_mean},
        {"median", rho_median},
        {"min", sorted.empty() ? 0.0 : sorted.front()},
        {"trajectories", rhos.size()}}},
      {"progress_sign_accuracy",
       {{"model", sign_n ? double(sign_ok) / double(sign_n) : 0.0},
        {"majority_class", majority},
        {"samples", sign_n},
        {"true_decrease_share", sign_n ? double(true_down) / double(sign_n) : 0.0}}}};
  return r;
}

std::string stage1_report_markdown(const nlohmann::json& r) {
  std::ostringstream s;
  char buf[512];
  auto row = [&](const char* name, const nlohmann::json& m) {
    std::snprintf(buf, sizeof buf, "| %s | %.4f | %.4f | %.4f | %.4f | %.4f |\n", name, double(m["dx"]),
                  double(m["dy"]), double(m["dlog_s"]), double(m["dtheta"]), double(m["mean"]));
    s << buf;
  };
  s << "Stage 1 on the " << r.value("split", std::string("?")) << " split: " << r["trajectories"]
    << " trajectories, " << r["windows"] << " windows";
  if (r.contains("weights")) s << "; weights " << r["weights"].get<std::string>();
  s << ".\n\n";
  std::snprintf(buf, sizeof buf, "Next latent: smooth-L1 %.5f, 1 − cos %.5f.\n\n",
                double(r["latent"]["smooth_l1"]), double(r["latent"]["one_minus_cosine"]));
  s << buf;
  s << "MAE in σ units (" << r["current_error_mae"]["samples"] << " valid current labels, "
    << r["next_error_mae"]["samples"] << " steps with both labels valid):\n\n";
  s << "| predictor | Δx | Δy | Δlog s | Δθ | mean |\n|---|---:|---:|---:|---:|---:|\n";
  row("ê_t (model)", r["current_error_mae"]["model"]);
  row("e_t: training mean", r["current_error_mae"]["mean"]);
  row("ê_{t+1} (model)", r["next_error_mae"]["model"]);
  row("e_{t+1}: no change (= e_t)", r["next_error_mae"]["no_change"]);
  row("e_{t+1}: training mean", r["next_error_mae"]["mean"]);
  std::snprintf(
      buf, sizeof buf,
      "\nNext-error MAE vs \"no change\": %+.1f %% (positive = the model is better).\n\n"
      "Progress: per-trajectory Spearman ρ between d(ê_t) and d(e_t): mean %.3f, median %.3f, min %.3f "
      "over %d trajectories. Sign of d(ê_{t+1}) − d(ê_t) against the sign of d(e_{t+1}) − d(e_t): "
      "%.1f %% correct over %lld steps (always guessing the majority sign: %.1f %%).\n",
      100.0 * double(r["next_error_mae"]["improvement_over_no_change"]),
      double(r["progress_spearman"]["mean"]), double(r["progress_spearman"]["median"]),
      double(r["progress_spearman"]["min"]), int(r["progress_spearman"]["trajectories"]),
      100.0 * double(r["progress_sign_accuracy"]["model"]), (long long)r["progress_sign_accuracy"]["samples"],
      100.0 * double(r["progress_sign_accuracy"]["majority_class"]));
  s << buf;
  return s.str();
}

}  // namespace wm::train
