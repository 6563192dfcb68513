#include "train/stage2_eval.h"

#include <cmath>
#include <cstdio>
#include <sstream>

#include "core/autograd.h"

namespace wm::train {

namespace {

constexpr int kJoints = 7;
const char* kErr[4] = {"dx", "dy", "dlog_s", "dtheta"};
const char* kJointNames[kJoints] = {"q1", "q2", "q3", "q4", "q5", "q6", "q7"};

double smooth_l1(double d, double beta) {
  const double a = std::abs(d);
  return beta > 0 && a < beta ? 0.5 * a * a / beta : a - 0.5 * beta;
}

// Per-component mean absolute error and mean smooth-L1 of n-vectors.
struct ErrorStats {
  int dims = 0;
  std::vector<double> abs_sum;
  double sl1_sum = 0;
  int64_t n = 0;
  explicit ErrorStats(int d = 0) : dims(d), abs_sum(size_t(d), 0.0) {}
  void add(const float* pred, const float* target, double beta) {
    for (int c = 0; c < dims; ++c) {
      const double d = double(pred[c]) - target[c];
      abs_sum[c] += std::abs(d), sl1_sum += smooth_l1(d, beta);
    }
    ++n;
  }
  nlohmann::json json(const char* const* names) const {
    nlohmann::json j, per = nlohmann::json::object();
    double total = 0;
    for (int c = 0; c < dims; ++c) {
      const double m = n ? abs_sum[c] / double(n) : 0.0;
      per[names[c]] = m;
      total += m;
    }
    j["mae"] = per;
    j["mae_mean"] = dims ? total / dims : 0.0;
    j["smooth_l1"] = n && dims ? sl1_sum / double(n * dims) : 0.0;
    return j;
  }
};

// Contraction of imagined rollouts: see stage2_eval.h.
struct Contraction {
  int64_t n = 0, contracting = 0, hinge_ok = 0;
  double d0 = 0, dK = 0, hinge = 0;
  void add(const double* d, int K, double d_t, const Stage2LossConfig& cfg) {
    ++n;
    d0 += d[0], dK += d[K];
    contracting += d[K] < d[0];
    bool ok = true;
    double h = 0;
    for (int k = 1; k <= K; ++k) {
      const double bound = std::pow(cfg.rho, k) * d_t + cfg.epsilon;
      ok &= d[k] <= bound;
      h += std::max(0.0, d[k] - bound);
    }
    hinge_ok += ok, hinge += h / K;
  }
  nlohmann::json json() const {
    const double N = double(std::max<int64_t>(1, n));
    return {{"contracting_share", double(contracting) / N},
            {"hinge_every_k_share", double(hinge_ok) / N},
            {"l_contract", hinge / N},
            {"mean_d0", d0 / N},
            {"mean_dK", dK / N},
            {"samples", n}};
  }
};

}  // namespace

std::array<float, 7> mean_action(const data::FeatureDatasetReader& reader,
                                 const std::vector<int64_t>& indices, ActionSource action) {
  std::array<double, kJoints> sum{};
  int64_t n = 0;
  for (int64_t i : indices) {
    const data::FeatureTrajectory f = reader.read(i, /*with_inputs=*/false);
    // a_t of the step t → t+1, as ModelData::from_features defines it (its a_prev[t+1]).
    for (int64_t t = 0; t + 1 < f.frames; ++t, ++n)
      for (int j = 0; j < kJoints; ++j)
        sum[j] += action == ActionSource::kFiniteDifference ? float((f.q[t + 1][j] - f.q[t][j]) / f.dt[t + 1])
                                                            : float(f.dq[t][j]);
  }
  std::array<float, 7> mean{};
  for (int j = 0; j < kJoints; ++j) mean[j] = n ? float(sum[j] / double(n)) : 0.f;
  return mean;
}

nlohmann::json evaluate_stage2(const nn::WorldModel& wm, const nn::Policy& policy, const TrajectorySet& split,
                               const std::array<float, 7>& mean, const Stage2LossConfig& cfg, int64_t batch) {
  NoGradGuard no_grad;
  const int K = cfg.K;
  const double beta = cfg.beta;
  ErrorStats act_policy(kJoints), act_zero(kJoints), act_mean(kJoints);
  ErrorStats next_policy(4), next_logged(4), next_zero(4);
  Contraction c_policy, c_logged, c_zero;
  int64_t windows = 0;
  const std::vector<float> zeros(kJoints, 0.f);
  for (const auto& w : ordered_batches(split, batch)) {
    const WindowBatch b = make_batch(split, w, wm.cfg.history);
    const Stage2Outputs o = stage2_forward(wm, policy, b, cfg);
    const FixedActionRollout logged = rollout_fixed_action(wm, b, o.latents, b.a_t, K);
    const FixedActionRollout zero =
        rollout_fixed_action(wm, b, o.latents, Tensor::zeros(b.a_t.shape(), b.a_t.dtype()), K);
    const Tensor a0 = o.a0.contiguous(), e1 = o.e_hat_next.contiguous(),
                 d = o.d_hat.contiguous().to(DType::F64);
    const Tensor e1_logged = logged.e_hat_next.contiguous(), e1_zero = zero.e_hat_next.contiguous();
    const Tensor d_logged = logged.d_hat.contiguous().to(DType::F64),
                 d_zero = zero.d_hat.contiguous().to(DType::F64);
    const float *a_t = b.a_t.data<float>(), *e_tp1 = b.e_tp1.data<float>();
    const float *m0 = b.m_t.data<float>(), *m1 = b.m_tp1.data<float>(), *d_t = o.d_t.data<float>();
    for (int64_t s = 0; s < b.B; ++s, ++windows) {
      act_policy.add(a0.data<float>() + s * kJoints, a_t + s * kJoints, beta);
      act_zero.add(zeros.data(), a_t + s * kJoints, beta);
      act_mean.add(mean.data(), a_t + s * kJoints, beta);
      if (m0[s] > 0 && m1[s] > 0) {
        next_policy.add(e1.data<float>() + s * 4, e_tp1 + s * 4, beta);
        next_logged.add(e1_logged.data<float>() + s * 4, e_tp1 + s * 4, beta);
        next_zero.add(e1_zero.data<float>() + s * 4, e_tp1 + s * 4, beta);
      }
      if (m0[s] > 0) {
        c_policy.add(d.data<double>() + s * (K + 1), K, d_t[s], cfg);
        c_logged.add(d_logged.data<double>() + s * (K + 1), K, d_t[s], cfg);
        c_zero.add(d_zero.data<double>() + s * (K + 1), K, d_t[s], cfg);
      }
    }
  }
  nlohmann::json r = {
      {"trajectories", split.trajectories.size()},
      {"windows", windows},
      {"K", K},
      {"rho", cfg.rho},
      {"epsilon", cfg.epsilon},
      {"smooth_l1_beta", beta},
      {"action",
       {{"policy", act_policy.json(kJointNames)},
        {"zero", act_zero.json(kJointNames)},
        {"mean", act_mean.json(kJointNames)},
        {"samples", act_policy.n}}},
      {"next_error",
       {{"policy", next_policy.json(kErr)},
        {"logged_action", next_logged.json(kErr)},
        {"zero_action", next_zero.json(kErr)},
        {"samples", next_policy.n}}},
      {"contraction",
       {{"policy", c_policy.json()}, {"logged_action", c_logged.json()}, {"zero_action", c_zero.json()}}}};
  return r;
}

std::string stage2_report_markdown(const nlohmann::json& r) {
  std::ostringstream s;
  char buf[768];
  s << "Stage 2 on the " << r.value("split", std::string("?")) << " split: " << r["trajectories"]
    << " trajectories, " << r["windows"] << " windows";
  if (r.contains("weights")) s << "; policy " << r["weights"].get<std::string>();
  if (r.contains("world_model")) s << "; world model " << r["world_model"].get<std::string>();
  s << ".\n\n";
  s << "Action a_t against the logged action (rad/s), MAE per joint, mean MAE and mean smooth-L1 (β = "
    << double(r["smooth_l1_beta"]) << "), over " << r["action"]["samples"] << " windows:\n\n";
  s << "| predictor | q1 | q2 | q3 | q4 | q5 | q6 | q7 | mean MAE | smooth-L1 |\n"
       "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n";
  auto act_row = [&](const char* name, const nlohmann::json& m) {
    s << "| " << name;
    for (const char* j : kJointNames) {
      std::snprintf(buf, sizeof buf, " | %.4f", double(m["mae"][j]));
      s << buf;
    }
    std::snprintf(buf, sizeof buf, " | %.4f | %.5f |\n", double(m["mae_mean"]), double(m["smooth_l1"]));
    s << buf;
  };
  act_row("policy", r["action"]["policy"]);
  act_row("zero action", r["action"]["zero"]);
  act_row("training-mean action", r["action"]["mean"]);
  s << "\nNext error ê_{t+1} = g(f(z_t, q_t, a·Δt, Δt), z_g) against the observed e_{t+1} (σ units, "
    << r["next_error"]["samples"] << " steps with m_t·m_{t+1} = 1); smooth-L1 is L_next:\n\n";
  s << "| action fed to the world model | Δx | Δy | Δlog s | Δθ | mean MAE | L_next |\n"
       "|---|---:|---:|---:|---:|---:|---:|\n";
  auto next_row = [&](const char* name, const nlohmann::json& m) {
    std::snprintf(buf, sizeof buf, "| %s | %.4f | %.4f | %.4f | %.4f | %.4f | %.5f |\n", name,
                  double(m["mae"]["dx"]), double(m["mae"]["dy"]), double(m["mae"]["dlog_s"]),
                  double(m["mae"]["dtheta"]), double(m["mae_mean"]), double(m["smooth_l1"]));
    s << buf;
  };
  next_row("policy a_t", r["next_error"]["policy"]);
  next_row("logged a_t^D", r["next_error"]["logged_action"]);
  next_row("zero", r["next_error"]["zero_action"]);
  const int K = r["K"];
  std::snprintf(
      buf, sizeof buf,
      "\nImagined %d-step rollouts in the frozen world model (%lld windows with m_t = 1; ê_0 = "
      "g(z_t, z_g)). Contracting: d(ê_%d) < d(ê_0). Hinge at every k: d(ê_k) ≤ %.3g^k·d(e_t) + %.3g "
      "for k = 1 … %d.\n\n",
      K, (long long)r["contraction"]["policy"]["samples"], K, double(r["rho"]), double(r["epsilon"]), K);
  s << buf;
  s << "| actions | contracting | hinge at every k | L_contract | mean d(ê_0) | mean d(ê_K) |\n"
       "|---|---:|---:|---:|---:|---:|\n";
  auto c_row = [&](const char* name, const nlohmann::json& m) {
    std::snprintf(buf, sizeof buf, "| %s | %.1f %% | %.1f %% | %.5f | %.4f | %.4f |\n", name,
                  100.0 * double(m["contracting_share"]), 100.0 * double(m["hinge_every_k_share"]),
                  double(m["l_contract"]), double(m["mean_d0"]), double(m["mean_dK"]));
    s << buf;
  };
  c_row("policy", r["contraction"]["policy"]);
  c_row("logged a_t^D held", r["contraction"]["logged_action"]);
  c_row("zero", r["contraction"]["zero_action"]);
  return s.str();
}

std::string stage2_comparison_markdown(const std::vector<std::pair<std::string, nlohmann::json>>& reports) {
  std::ostringstream s;
  char buf[768];
  s << "| run | split | windows | action MAE (rad/s) | action smooth-L1 | L_next | next-error MAE (σ) | "
       "contracting | hinge at every k | L_contract |\n"
       "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|\n";
  for (const auto& [name, r] : reports) {
    const nlohmann::json &a = r["action"]["policy"], &n = r["next_error"]["policy"],
                         &c = r["contraction"]["policy"];
    std::snprintf(buf, sizeof buf,
                  "| %s | %s | %lld | %.4f | %.5f | %.5f | %.4f | %.1f %% | %.1f %% | %.5f |\n", name.c_str(),
                  r.value("split", std::string("?")).c_str(), (long long)r["windows"], double(a["mae_mean"]),
                  double(a["smooth_l1"]), double(n["smooth_l1"]), double(n["mae_mean"]),
                  100.0 * double(c["contracting_share"]), 100.0 * double(c["hinge_every_k_share"]),
                  double(c["l_contract"]));
    s << buf;
  }
  if (!reports.empty()) {
    const nlohmann::json& r = reports.front().second;
    std::snprintf(
        buf, sizeof buf,
        "\nPolicy rows. Contracting: d(ê_K) < d(ê_0) over imagined K-step rollouts in each run's own "
        "frozen world model (K = %d for the first run); hinge at every k: d(ê_k) ≤ ρ^k·d(e_t) + ε "
        "for k = 1 … K. Runs on different world models are judged by different models: compare the "
        "action and label-based columns across them, the imagined ones within a world model.\n",
        int(r["K"]));
    s << buf;
  }
  return s.str();
}

}  // namespace wm::train
