#include "train/stage1_loss.h"

#include <array>
#include <map>

#include "core/autograd.h"
#include "core/ops/elementwise.h"
#include "core/ops/loss.h"
#include "core/ops/reduce.h"
#include "core/ops/shape_ops.h"

namespace wm::train {

Stage1LossConfig read_stage1_loss_config(ConfigReader& r) {
  Stage1LossConfig c;
  c.lambda_e = r.number_in("lambda_e", 0.0, 1e6, c.lambda_e);
  c.lambda_f = r.number_in("lambda_f", 0.0, 1e6, c.lambda_f);
  c.lambda_delta = r.number_in("lambda_delta", 0.0, 1e6, c.lambda_delta);
  c.beta = r.number_in("smooth_l1_beta", 0.0, 1e6, c.beta);
  c.latent = r.boolean("latent", c.latent);
  r.finish();
  return c;
}

Tensor smooth_l1_elementwise(const Tensor& pred, const Tensor& target, double beta) {
  const Tensor a = abs(sub(pred, target));
  if (beta == 0) return a;
  // c = min(|d|, β): c·(|d| − c/2)/β is ½d²/β inside and |d| − β/2 outside, with the right gradient in both.
  const Tensor c = clamp(a, 0.0, beta);
  return mul(mul(c, sub(a, mul(c, 0.5))), 1.0 / beta);
}

std::vector<int64_t> successor_windows(const WindowBatch& b) {
  std::vector<int64_t> next(size_t(b.B), -1);
  if (int64_t(b.windows.size()) != b.B) return next;  // a hand-made batch: nothing is known to repeat
  std::map<std::array<int32_t, 4>, int64_t> online;   // (trajectory, t, shift x, y) -> sample
  for (int64_t s = 0; s < b.B; ++s) {
    const WindowRef& w = b.windows[size_t(s)];
    online.try_emplace({w.traj, w.t, w.shift_x, w.shift_y}, s);
  }
  for (int64_t s = 0; s < b.B; ++s) {
    const WindowRef& w = b.windows[size_t(s)];
    const auto it = online.find({w.traj, w.t + 1, w.shift_x, w.shift_y});
    if (it != online.end()) next[size_t(s)] = it->second;
  }
  return next;
}

namespace {

// The stop-gradient next-latent target: the encoder on frames t−h+1 … t+1 with their joint states, previous
// actions and Δt. That is exactly the online input of window t+1 of the same trajectory and shift (the
// goal does not enter the encoder), so where the batch holds that window — runs of consecutive windows do,
// for all but each run's last — its z_t, detached, is the target, and the encoder runs for the rest only.
Tensor next_latent_target(const nn::WorldModel& model, const WindowBatch& b, const Tensor& v,
                          const Tensor& z_t) {
  const int64_t B = b.B, L = b.L;
  NoGradGuard no_grad;
  const std::vector<int64_t> next = successor_windows(b);
  std::vector<int64_t> rest;
  for (int64_t s = 0; s < B; ++s)
    if (next[size_t(s)] < 0) rest.push_back(s);
  const auto encode = [&](const Index& rows) {
    const auto pick = [&](const Tensor& x) { return index_select(x.narrow(1, 1, L), 0, rows); };
    return model.encoder->forward(pick(v.detach()), pick(b.q), pick(b.a_prev), pick(b.dt));
  };
  if (int64_t(rest.size()) == B)
    return model.encoder->forward(v.narrow(1, 1, L).detach(), b.q.narrow(1, 1, L), b.a_prev.narrow(1, 1, L),
                                  b.dt.narrow(1, 1, L));
  // Rows 0 … B−1 of the pool are the batch's own z_t, rows B … the targets computed here.
  std::vector<int64_t> source(static_cast<size_t>(B));
  for (int64_t s = 0, r = 0; s < B; ++s) source[size_t(s)] = next[size_t(s)] >= 0 ? next[size_t(s)] : B + r++;
  const Tensor pool = rest.empty() ? z_t.detach() : concat({z_t.detach(), encode(Index(rest))}, 0);
  return index_select(pool, 0, Index(std::move(source)));
}

}  // namespace

Stage1Outputs stage1_forward(const nn::WorldModel& model, const WindowBatch& b, const Stage1LossConfig& cfg,
                             const Tensor& fixed_target) {
  const int64_t B = b.B, L = b.L, D = model.cfg.latent;
  if (L != model.cfg.tokens())
    throw std::invalid_argument("stage1_forward: the batch has windows of " + std::to_string(L) +
                                " tokens, the model's history needs " + std::to_string(model.cfg.tokens()));
  Stage1Outputs o;
  const Tensor v_all = model.adapter->forward(b.images);                         // (U, D)
  const Tensor v = index_select(v_all, 0, b.token_rows).reshape({B, L + 1, D});  // frames t−h … t+1
  const Tensor v_g = index_select(v_all, 0, b.goal_rows);                        // (B, D)
  o.z_t = model.encoder->forward(v.narrow(1, 0, L), b.q.narrow(1, 0, L), b.a_prev.narrow(1, 0, L),
                                 b.dt.narrow(1, 0, L));
  if (fixed_target.defined()) {
    o.z_target = fixed_target;
  } else {
    o.z_target = next_latent_target(model, b, v, o.z_t);
  }
  o.z_g = model.encoder->encode_goal(v_g);
  o.z_pred = model.dyn->forward(o.z_t, b.q_t, mul(b.a_t, b.dt_t), b.dt_t);
  o.e_hat_t = model.err->forward(o.z_t, o.z_g);
  o.e_hat_tp1 = model.err->forward(o.z_pred, o.z_g);

  o.l_z_smooth_l1 = smooth_l1_loss(o.z_pred, o.z_target, cfg.beta);
  o.l_z_cosine = mean(rsub(1.0, cosine_similarity(o.z_pred, o.z_target, -1)));
  o.l_e_current = masked_mean(smooth_l1_elementwise(o.e_hat_t, b.e_t, cfg.beta), b.m_t);
  o.l_e_next = masked_mean(smooth_l1_elementwise(o.e_hat_tp1, b.e_tp1, cfg.beta), b.m_tp1);
  if (cfg.lambda_delta > 0)
    o.l_e_delta =
        masked_mean(smooth_l1_elementwise(sub(o.e_hat_tp1, o.e_hat_t), sub(b.e_tp1, b.e_t), cfg.beta),
                    mul(b.m_t, b.m_tp1));

  Tensor loss;
  auto add_term = [&](const Tensor& term, double weight) {
    if (weight == 0) return;
    const Tensor t = weight == 1 ? term : mul(term, weight);
    loss = loss.defined() ? add(loss, t) : t;
  };
  if (cfg.latent) {
    add_term(o.l_z_smooth_l1, 1.0);
    add_term(o.l_z_cosine, 1.0);
  }
  add_term(o.l_e_current, cfg.lambda_e);
  add_term(o.l_e_next, cfg.lambda_f);
  if (cfg.lambda_delta > 0) add_term(o.l_e_delta, cfg.lambda_delta);
  if (!loss.defined()) throw std::invalid_argument("stage1_forward: every loss term is switched off");
  o.loss = loss;
  return o;
}

}  // namespace wm::train
