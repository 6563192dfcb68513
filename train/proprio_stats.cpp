#include "train/proprio_stats.h"

#include <cmath>
#include <stdexcept>
#include <vector>

namespace wm::train {

namespace {

struct ProprioStats {
  std::vector<double> q_mean, q_std, a_rms, step_rms;
  double dt_mean = 0, dt_std = 0;
};

ProprioStats proprio_stats(const TrajectorySet& train, int64_t J) {
  std::vector<double> q_sum(J, 0), q_sq(J, 0), a_sq(J, 0), step_sq(J, 0);
  double n = 0, n_action = 0, dt_sum = 0, dt_sq = 0;
  for (const ModelData& d : train.trajectories)
    for (int64_t k = 0; k < d.frames; ++k) {
      const double dt = d.dt[size_t(k)];
      n += 1, dt_sum += dt, dt_sq += dt * dt;
      for (int64_t j = 0; j < J; ++j) {
        const double q = d.q[size_t(k * J + j)];
        q_sum[j] += q, q_sq[j] += q * q;
      }
      if (k == 0) continue;  // no action led into the first frame
      n_action += 1;
      for (int64_t j = 0; j < J; ++j) {
        const double a = d.a_prev[size_t(k * J + j)];
        a_sq[j] += a * a, step_sq[j] += a * dt * a * dt;
      }
    }
  if (n < 2 || n_action < 1)
    throw std::runtime_error("fit_proprio_norm: the training split has too few frames");
  std::vector<double> q_mean(J), q_std(J), a_rms(J), step_rms(J);
  for (int64_t j = 0; j < J; ++j) {
    q_mean[j] = q_sum[j] / n;
    q_std[j] = std::sqrt(std::max(0.0, q_sq[j] / n - q_mean[j] * q_mean[j]));
    a_rms[j] = std::sqrt(a_sq[j] / n_action);
    step_rms[j] = std::sqrt(step_sq[j] / n_action);
  }
  const double dt_mean = dt_sum / n, dt_std = std::sqrt(std::max(0.0, dt_sq / n - dt_mean * dt_mean));
  return {q_mean, q_std, a_rms, step_rms, dt_mean, dt_std};
}

}  // namespace

void fit_proprio_norm(nn::WorldModel& model, const TrajectorySet& train) {
  if (model.cfg.action_dim != model.cfg.q_dim)
    throw std::invalid_argument("fit_proprio_norm: the model's action and joint dimensions differ");
  const ProprioStats s = proprio_stats(train, model.cfg.q_dim);
  model.encoder->proprio->set(s.q_mean, s.q_std, s.a_rms, s.dt_mean, s.dt_std);
  model.dyn->proprio->set(s.q_mean, s.q_std, s.step_rms, s.dt_mean, s.dt_std);
}

void fit_policy_norm(nn::Policy& policy, const TrajectorySet& train) {
  if (policy.cfg.action_dim != policy.cfg.q_dim)
    throw std::invalid_argument("fit_policy_norm: the policy's action and joint dimensions differ");
  const ProprioStats s = proprio_stats(train, policy.cfg.q_dim);
  policy.proprio->set(s.q_mean, s.q_std, s.a_rms, 0.0, 0.0);
}

}  // namespace wm::train
