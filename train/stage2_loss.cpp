#include "train/stage2_loss.h"

#include <cmath>
#include <stdexcept>
#include <vector>

#include "core/autograd.h"
#include "core/ops/elementwise.h"
#include "core/ops/loss.h"
#include "core/ops/reduce.h"
#include "core/ops/shape_ops.h"
#include "train/stage1_loss.h"

namespace wm::train {

Stage2LossConfig read_stage2_loss_config(ConfigReader& r) {
  Stage2LossConfig c;
  c.lambda_n = r.number_in("lambda_n", 0.0, 1e6, c.lambda_n);
  c.lambda_c = r.number_in("lambda_c", 0.0, 1e6, c.lambda_c);
  c.lambda_0 = r.number_in("lambda_0", 0.0, 1e6, c.lambda_0);
  c.K = int(r.integer_in("K", 1, 64, c.K));
  c.rho = r.number_in("rho", 0.0, 1.0, c.rho);
  c.epsilon = r.number_in("epsilon", 0.0, 1e3, c.epsilon);
  c.near_scale = r.number_in("near_scale", 1e-9, 1e6, c.near_scale);
  c.beta = r.number_in("smooth_l1_beta", 0.0, 1e6, c.beta);
  r.finish();
  return c;
}

Tensor servo_distance(const Tensor& e) {
  return sqrt(add(mean(square(e), {-1}, true), 1e-12));  // (B, E) -> (B, 1)
}

Stage2Latents stage2_latents(const nn::WorldModel& wm, const WindowBatch& b) {
  const int64_t B = b.B, L = b.L, D = wm.cfg.latent;
  if (L != wm.cfg.tokens())
    throw std::invalid_argument("stage2: the batch has windows of " + std::to_string(L) +
                                " tokens, the world model's history needs " +
                                std::to_string(wm.cfg.tokens()));
  if (!b.images.defined())
    throw std::invalid_argument("stage2: the batch was made without images, so its latents must be given");
  NoGradGuard no_grad;
  Stage2Latents z;
  // Every distinct frame of the batch (t−h … t+1) and goal image through the frozen adapter: the t+1 frame
  // of one window is the t frame of the next one in its run, so this is hardly more than t−h … t.
  const Tensor v_all = wm.adapter->forward(b.images);                            // (U, D)
  const Tensor v = index_select(v_all, 0, b.token_rows).reshape({B, L + 1, D});  // frames t−h … t+1
  z.z_t = wm.encoder->forward(v.narrow(1, 0, L), b.q.narrow(1, 0, L), b.a_prev.narrow(1, 0, L),
                              b.dt.narrow(1, 0, L));                     // (B, D)
  z.z_g = wm.encoder->encode_goal(index_select(v_all, 0, b.goal_rows));  // (B, D)
  return z;
}

namespace {

// One imagined step: z_k = f(z, q, a·Δt, Δt), q_k = q + a·Δt, the history drops its oldest state.
struct Imagined {
  Tensor z, q, q_hist;
};
Imagined imagine_step(const nn::WorldModel& wm, const Tensor& z, const Tensor& q, const Tensor& q_hist,
                      const Tensor& a, const Tensor& dt) {
  const Tensor dq = mul(a, dt);  // (B, action_dim)
  Imagined n;
  n.z = wm.dyn->forward(z, q, dq, dt);
  n.q = add(q, dq);
  const int64_t H = q_hist.size(1);
  n.q_hist = H == 1 ? n.q.unsqueeze(1) : concat({q_hist.narrow(1, 1, H - 1), n.q.unsqueeze(1)}, 1);
  return n;
}

void check_policy_fits(const nn::WorldModel& wm, const nn::Policy& policy) {
  if (policy.cfg.latent != wm.cfg.latent || policy.cfg.history != wm.cfg.history ||
      policy.cfg.q_dim != wm.cfg.q_dim || policy.cfg.action_dim != wm.cfg.action_dim)
    throw std::invalid_argument("stage2: the policy (latent " + std::to_string(policy.cfg.latent) +
                                ", history " + std::to_string(policy.cfg.history) +
                                ") does not fit the world model (latent " + std::to_string(wm.cfg.latent) +
                                ", history " + std::to_string(wm.cfg.history) + ")");
}

}  // namespace

Stage2Outputs stage2_forward(const nn::WorldModel& wm, const nn::Policy& policy, const WindowBatch& b,
                             const Stage2LossConfig& cfg, const Stage2Latents* given) {
  check_policy_fits(wm, policy);
  if (cfg.K < 1) throw std::invalid_argument("stage2_forward: K must be at least 1");
  Stage2Outputs o;
  o.latents = given ? *given : stage2_latents(wm, b);
  const Tensor& z_t = o.latents.z_t;
  const Tensor& z_g = o.latents.z_g;
  const int64_t L = b.L;
  const Tensor dt = b.dt_t;                // (B, 1): Δt of the step t → t+1, held for every imagined step
  o.d_t = servo_distance(b.e_t).detach();  // (B, 1) label, constant
  Tensor d0;
  {
    NoGradGuard no_grad;
    d0 = servo_distance(wm.err->forward(z_t, z_g));
  }

  Tensor z = z_t, q = b.q_t, q_hist = b.q.narrow(1, 0, L);  // q_hist (B, h+1, q_dim): q_{t−h} … q_t
  std::vector<Tensor> d_k, pen;
  std::vector<Tensor> hinges;
  for (int k = 1; k <= cfg.K; ++k) {
    const Tensor a = policy.forward(z, z_g, q_hist);  // a_{k−1} (B, action_dim)
    const Imagined n = imagine_step(wm, z, q, q_hist, a, dt);
    const Tensor e_hat = wm.err->forward(n.z, z_g);  // ê_k (B, 4)
    if (k == 1) o.a0 = a, o.e_hat_next = e_hat;
    const Tensor d = servo_distance(e_hat);  // (B, 1)
    d_k.push_back(d);
    // [d(ê_k) − (ρ^k d(e_t) + ε)]_+
    hinges.push_back(relu(sub(d, add(mul(o.d_t, std::pow(cfg.rho, k)), cfg.epsilon))));
    pen.push_back(mean(square(mul(a, policy.proprio->action_scale)), {-1}, true));  // (B, 1)
    z = n.z, q = n.q, q_hist = n.q_hist;
  }
  const Tensor hinge = concat(hinges, 1), penalty = concat(pen, 1);  // (B, K)
  // Actions compared (and penalized) in the policy's action units: rad/s unless it normalizes them.
  const Tensor& unit = policy.proprio->action_scale;  // (action_dim)
  o.l_bc = smooth_l1_loss(mul(o.a0, unit), mul(b.a_t, unit), cfg.beta);
  o.l_next = masked_mean(smooth_l1_elementwise(o.e_hat_next, b.e_tp1, cfg.beta), mul(b.m_t, b.m_tp1));
  o.l_contract = masked_mean(hinge, b.m_t);                      // mean over k and the samples with m_t = 1
  const Tensor w_near = exp(mul(o.d_t, -1.0 / cfg.near_scale));  // (B, 1)
  o.l_near = masked_mean(mul(penalty, w_near), b.m_t);
  {
    std::vector<Tensor> all = {d0};
    for (const Tensor& d : d_k) all.push_back(d.detach());
    o.d_hat = concat(all, 1);  // (B, K+1)
  }

  Tensor loss = o.l_bc;
  auto add_term = [&](const Tensor& term, double weight) {
    if (weight == 0) return;
    loss = add(loss, weight == 1 ? term : mul(term, weight));
  };
  add_term(o.l_next, cfg.lambda_n);
  add_term(o.l_contract, cfg.lambda_c);
  add_term(o.l_near, cfg.lambda_0);
  o.loss = loss;
  return o;
}

FixedActionRollout rollout_fixed_action(const nn::WorldModel& wm, const WindowBatch& b,
                                        const Stage2Latents& latents, const Tensor& action, int K) {
  NoGradGuard no_grad;
  FixedActionRollout r;
  Tensor z = latents.z_t, q = b.q_t, q_hist = b.q.narrow(1, 0, b.L);
  std::vector<Tensor> d = {servo_distance(wm.err->forward(z, latents.z_g))};
  for (int k = 1; k <= K; ++k) {
    const Imagined n = imagine_step(wm, z, q, q_hist, action, b.dt_t);
    const Tensor e_hat = wm.err->forward(n.z, latents.z_g);
    if (k == 1) r.e_hat_next = e_hat;
    d.push_back(servo_distance(e_hat));
    z = n.z, q = n.q, q_hist = n.q_hist;
  }
  r.d_hat = concat(d, 1);
  return r;
}

}  // namespace wm::train
