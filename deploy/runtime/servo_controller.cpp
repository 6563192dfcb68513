#include "deploy/runtime/servo_controller.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <stdexcept>

namespace wm::deploy {

namespace {
double ms_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
}
}  // namespace

GainConfig parse_gain_config(ConfigReader& r) {
  GainConfig g;
  g.enabled = r.boolean("enabled", g.enabled);
  g.saturation = r.number_in("saturation", 1e-6, 1e6, g.saturation);
  g.minimum = r.number_in("minimum", 0.0, 1.0, g.minimum);
  r.finish();
  return g;
}

ServoController::ServoController(const FrozenModel& model, const GainConfig& gain, double nominal_period)
    : model_(model),
      gain_(gain),
      gain_enabled_(gain.enabled && model.info().predicted_error_gain),
      nominal_period_(nominal_period),
      ws_(model),
      L_(model.tokens()),
      D_(model.latent()),
      Q_(model.q_dim()),
      A_(model.action_dim()) {
  if (Q_ != kJoints || A_ != kJoints)
    throw std::invalid_argument("ServoController: the model has q_dim " + std::to_string(Q_) +
                                " and action_dim " + std::to_string(A_) + ", the arm " +
                                std::to_string(kJoints) + " joints");
  if (model.error_dim() != 4)
    throw std::invalid_argument("ServoController: the model predicts " + std::to_string(model.error_dim()) +
                                " error components, the servo coordinate has 4");
  if (!(nominal_period > 0)) throw std::invalid_argument("ServoController: nominal_period must be positive");
  v_.assign(size_t(L_ * D_), 0.0f);
  q_.assign(size_t(L_ * Q_), 0.0f);
  a_prev_.assign(size_t(L_ * A_), 0.0f);
  dt_.assign(size_t(L_), float(nominal_period));
  v_new_.assign(size_t(D_), 0.0f);
  z_.assign(size_t(D_), 0.0f);
  z_g_.assign(size_t(D_), 0.0f);
  e_.assign(size_t(model.error_dim()), 0.0f);
  act_.assign(size_t(A_), 0.0f);
}

void ServoController::start(const float* goal_input) {
  model_.adapt(goal_input, v_new_.data(), ws_);
  model_.encode_goal(v_new_.data(), z_g_.data(), ws_);
  started_ = true;
  has_frame_ = false;
}

const PolicyUpdate& ServoController::update(const float* input, const JointVector& q, double t) {
  if (!started_) throw std::logic_error("ServoController::update before start()");
  auto t0 = std::chrono::steady_clock::now();
  model_.adapt(input, v_new_.data(), ws_);
  out_.adapter_ms = ms_since(t0);

  float qf[kJoints], af[kJoints];
  for (int j = 0; j < kJoints; ++j) qf[j] = float(q[size_t(j)]);
  if (!has_frame_) {
    // The first keyframe fills the whole history with no previous action, as the training windows do.
    for (int64_t k = 0; k < L_; ++k) {
      std::copy(v_new_.begin(), v_new_.end(), v_.begin() + k * D_);
      std::copy(qf, qf + Q_, q_.begin() + k * Q_);
    }
    std::fill(a_prev_.begin(), a_prev_.end(), 0.0f);
    std::fill(dt_.begin(), dt_.end(), float(nominal_period_));
    has_frame_ = true;
  } else {
    // The action that led into this frame: the joint displacement over the interval, as the training data's
    // finite-difference actions.
    const double dt = std::max(1e-3, t - t_last_);
    for (int j = 0; j < kJoints; ++j) af[j] = float((q[size_t(j)] - q_last_[size_t(j)]) / dt);
    std::copy(v_.begin() + D_, v_.end(), v_.begin());
    std::copy(q_.begin() + Q_, q_.end(), q_.begin());
    std::copy(a_prev_.begin() + A_, a_prev_.end(), a_prev_.begin());
    std::copy(dt_.begin() + 1, dt_.end(), dt_.begin());
    std::copy(v_new_.begin(), v_new_.end(), v_.end() - D_);
    std::copy(qf, qf + Q_, q_.end() - Q_);
    std::copy(af, af + A_, a_prev_.end() - A_);
    dt_.back() = float(dt);
  }
  q_last_ = q;
  t_last_ = t;

  t0 = std::chrono::steady_clock::now();
  model_.encode(v_.data(), q_.data(), a_prev_.data(), dt_.data(), L_, z_.data(), ws_);
  model_.predict_error(z_.data(), z_g_.data(), e_.data(), ws_);
  out_.encoder_ms = ms_since(t0);
  t0 = std::chrono::steady_clock::now();
  model_.act(z_.data(), z_g_.data(), q_.data(), act_.data(), ws_);
  out_.policy_ms = ms_since(t0);

  double sq = 0;
  for (size_t k = 0; k < 4; ++k) out_.e_hat[k] = e_[k], sq += double(e_[k]) * e_[k];
  out_.d_hat = std::sqrt(sq / 4.0);
  out_.gain = gain_enabled_ ? std::clamp(out_.d_hat / gain_.saturation, gain_.minimum, 1.0) : 1.0;
  if (!std::isfinite(out_.gain)) out_.gain = 0;  // a NaN d(ê) must not pass through clamp as NaN
  for (int j = 0; j < kJoints; ++j) {
    out_.action[size_t(j)] = act_[size_t(j)];
    out_.scaled[size_t(j)] = out_.gain * act_[size_t(j)];
  }
  return out_;
}

}  // namespace wm::deploy
