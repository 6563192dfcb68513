#include "nn/world_model.h"

#include <cmath>
#include <stdexcept>
#include <string>

#include "core/ops/elementwise.h"
#include "core/ops/matmul.h"
#include "core/ops/pool.h"
#include "core/ops/reduce.h"
#include "core/ops/shape_ops.h"

namespace wm::nn {

namespace {

std::string dims(std::initializer_list<int64_t> d) { return Shape(d).str(); }

// Spatial size after a 3x3 convolution with padding 1.
int64_t conv3_out(int64_t s, int stride) { return (s + 2 - 3) / stride + 1; }

void check_batch_rows(const char* module, const char* what, const Tensor& t, int64_t batch, int64_t width) {
  if (t.dim() != 2 || t.size(0) != batch || t.size(1) != width)
    throw std::invalid_argument(std::string(module) + ": expected " + what + " " + dims({batch, width}) +
                                ", got " + t.shape().str());
}

}  // namespace

WorldModelConfig WorldModelConfig::tiny() {
  WorldModelConfig c;
  c.latent = 8;
  c.layers = 2;
  c.heads = 2;
  c.ff = 16;
  c.history = 2;
  c.adapter_widths = {4, 4, 4};
  c.pool = 2;
  c.groups = 2;
  c.error_dim = 4;
  c.dynamics_hidden = 12;
  c.error_hidden = 10;
  c.q_dim = 3;
  c.action_dim = 3;
  c.in_channels = 3;
  c.image_size = 8;
  return c;
}

// ---------------------------------------------------------------------------------------------- proprio

ProprioNorm::ProprioNorm(int64_t q_dim, int64_t action_dim) {
  q_mean = register_buffer("q_mean", Tensor::zeros({q_dim}));
  q_scale = register_buffer("q_scale", Tensor::ones({q_dim}));
  action_scale = register_buffer("action_scale", Tensor::ones({action_dim}));
  dt_mean = register_buffer("dt_mean", Tensor::zeros({1}));
  dt_scale = register_buffer("dt_scale", Tensor::ones({1}));
}

Tensor ProprioNorm::q(const Tensor& x) const { return mul(sub(x, q_mean), q_scale); }
Tensor ProprioNorm::action(const Tensor& a) const { return mul(a, action_scale); }
Tensor ProprioNorm::action_from_unit(const Tensor& u) const { return div(u, action_scale); }
Tensor ProprioNorm::dt(const Tensor& x) const { return mul(sub(x, dt_mean), dt_scale); }

void ProprioNorm::set(const std::vector<double>& qm, const std::vector<double>& qs,
                      const std::vector<double>& ar, double dm, double ds) {
  if (int64_t(qm.size()) != q_mean.numel() || int64_t(qs.size()) != q_mean.numel() ||
      int64_t(ar.size()) != action_scale.numel())
    throw std::invalid_argument("ProprioNorm::set: statistics of the wrong size");
  auto inverse = [](double s) { return s > 1e-8 ? 1.0 / s : 1.0; };
  auto fill = [](Tensor& t, const std::vector<double>& v) {
    t.copy_(Tensor::from_vector(v, {int64_t(v.size())}, t.dtype()));
  };
  std::vector<double> qi(qs.size()), ai(ar.size());
  for (size_t i = 0; i < qs.size(); ++i) qi[i] = inverse(qs[i]);
  for (size_t i = 0; i < ar.size(); ++i) ai[i] = inverse(ar[i]);
  fill(q_mean, qm), fill(q_scale, qi), fill(action_scale, ai);
  fill(dt_mean, {dm}), fill(dt_scale, {inverse(ds)});
}

// ---------------------------------------------------------------------------------------------- adapter

MaskMoments::MaskMoments(int64_t in_channels, int64_t image_size)
    : channels_(in_channels), size_(image_size) {
  std::vector<double> u(size_t(image_size * image_size)), v(u.size());
  for (int64_t i = 0; i < image_size; ++i)
    for (int64_t j = 0; j < image_size; ++j) {
      u[size_t(i * image_size + j)] = (double(j) + 0.5) / double(image_size) - 0.5;
      v[size_t(i * image_size + j)] = (double(i) + 0.5) / double(image_size) - 0.5;
    }
  u_ = Tensor::from_vector(u, {1, image_size * image_size});
  v_ = Tensor::from_vector(v, {1, image_size * image_size});
}

Tensor MaskMoments::forward(const Tensor& x) const {
  // x (N,C,S,S) -> m (N,S²)
  const Tensor m = x.narrow(1, channels_ - 1, 1).contiguous().flatten(1);
  const Tensor u = x.dtype() == u_.dtype() ? u_ : u_.to(x.dtype());
  const Tensor v = x.dtype() == v_.dtype() ? v_ : v_.to(x.dtype());
  // A tiny floor keeps an empty mask's averages at 0/floor = 0.
  const Tensor mass = add(sum(m, {1}, true), 1e-6);  // (N,1)
  auto average = [&](const Tensor& f) { return div(sum(mul(m, f), {1}, true), mass); };
  const Tensor mean_u = average(u), mean_v = average(v);
  const Tensor du = sub(u, mean_u), dv = sub(v, mean_v);  // (N,S²)
  const Tensor du2 = square(du), dv2 = square(dv);
  const Tensor r2 = add(du2, dv2);
  const Tensor re2 = sub(du2, dv2), im2 = mul(mul(du, dv), 2.0);                    // (du + i dv)²
  const Tensor re4 = sub(square(re2), square(im2)), im4 = mul(mul(re2, im2), 2.0);  // (du + i dv)⁴
  const Tensor norm2 = add(average(r2), 1e-9), norm4 = add(average(square(r2)), 1e-12);
  const double cells = double(size_ * size_);
  const Tensor log_area = mul(log(mul(add(mass, 0.5), 1.0 / cells)), 0.5);
  return concat({mul(mean_u, 4.0), mul(mean_v, 4.0), log_area, div(average(re2), norm2),
                 div(average(im2), norm2), div(average(re4), norm4), div(average(im4), norm4)},
                1);  // (N,7)
}

VisualAdapter::VisualAdapter(const WorldModelConfig& cfg_, Rng& rng) : cfg(cfg_) {
  if (cfg.adapter_widths.empty()) throw std::invalid_argument("VisualAdapter: adapter_widths is empty");
  if (cfg.pool <= 0 || cfg.image_size <= 0 || cfg.in_channels <= 0)
    throw std::invalid_argument("VisualAdapter: pool, image_size and in_channels must be positive");
  const int64_t n_anchor = cfg.in_channels * cfg.pool * cfg.pool;
  {
    Rng anchor_rng(cfg.anchor_seed);
    anchor_proj = register_buffer("anchor_proj", Tensor::randn({n_anchor, cfg.latent}, anchor_rng, DType::F32,
                                                               1.0 / std::sqrt(double(n_anchor))));
  }
  int64_t c = cfg.in_channels, s = cfg.image_size;
  for (size_t i = 0; i < cfg.adapter_widths.size(); ++i) {
    const int stride = i == 0 ? 1 : 2;
    const int64_t w = cfg.adapter_widths[i];
    const std::string k = std::to_string(i + 1);
    dw.push_back(register_module("dw" + k, std::make_shared<Conv2d>(c, c, 3, rng, stride, 1, int(c))));
    pw.push_back(register_module("pw" + k, std::make_shared<Conv2d>(c, w, 1, rng)));
    gn.push_back(register_module("gn" + k, std::make_shared<GroupNorm>(cfg.groups, w)));
    c = w;
    s = conv3_out(s, stride);
  }
  proj = register_module("proj", std::make_shared<Linear>(c * s * s, cfg.latent, rng));
  norm = register_module("norm", std::make_shared<LayerNorm>(cfg.latent));
  if (cfg.mask_moments) {
    moments = register_module("moments", std::make_shared<Linear>(MaskMoments::kFeatures, cfg.latent, rng));
    mask_moments = std::make_unique<MaskMoments>(cfg.in_channels, cfg.image_size);
  }
}

Tensor VisualAdapter::forward(const Tensor& x) const {
  if (x.dim() != 4 || x.size(1) != cfg.in_channels || x.size(2) != cfg.image_size ||
      x.size(3) != cfg.image_size)
    throw std::invalid_argument("VisualAdapter: expected input (N," + std::to_string(cfg.in_channels) + "," +
                                std::to_string(cfg.image_size) + "," + std::to_string(cfg.image_size) +
                                "), got " + x.shape().str());
  // The anchor is a fixed linear summary of the input, so the latent cannot collapse however the
  // residual branch trains.
  Tensor anchor = matmul(adaptive_avg_pool2d(x, cfg.pool, cfg.pool).flatten(1), anchor_proj);  // (N,D)
  Tensor h = x;
  for (size_t i = 0; i < dw.size(); ++i) h = gn[i]->forward_gelu(pw[i]->forward(dw[i]->forward(h)));
  Tensor residual = proj->forward(h.flatten(1));  // (N,D)
  Tensor v = norm->forward(add(anchor, residual));
  // After the norm, so that the shape summary reaches the encoder as a plain linear signal.
  if (moments) v = add(v, moments->forward(mask_moments->forward(x)));
  return v;
}

// ---------------------------------------------------------------------------------------------- encoder

TemporalEncoder::TemporalEncoder(const WorldModelConfig& cfg_, Rng& rng) : cfg(cfg_) {
  proprio = register_module("proprio", std::make_shared<ProprioNorm>(cfg.q_dim, cfg.action_dim));
  tok = register_module("tok", std::make_shared<Linear>(cfg.token_in(), cfg.latent, rng));
  pos = register_module("pos", std::make_shared<PositionalEmbedding>(cfg.tokens(), cfg.latent, rng));
  layers =
      register_module("layers", std::make_shared<TransformerEncoder>(
                                    TransformerConfig{cfg.latent, cfg.heads, cfg.ff, cfg.layers, true}, rng));
  norm = register_module("norm", std::make_shared<LayerNorm>(cfg.latent));
}

Tensor TemporalEncoder::encode_tokens(const Tensor& tokens) const {
  const Tensor x = pos->forward(tok->forward(tokens));  // (B,L,D)
  return norm->forward(layers->forward_row(x, x.size(1) - 1));
}

Tensor TemporalEncoder::forward(const Tensor& v, const Tensor& q, const Tensor& a_prev,
                                const Tensor& dt) const {
  if (v.dim() != 3 || v.size(2) != cfg.latent || v.size(1) < 1 || v.size(1) > cfg.tokens())
    throw std::invalid_argument("TemporalEncoder: expected v (B,L," + std::to_string(cfg.latent) +
                                ") with 1 <= L <= " + std::to_string(cfg.tokens()) + ", got " +
                                v.shape().str());
  const int64_t B = v.size(0), L = v.size(1);
  auto check = [&](const char* what, const Tensor& t, int64_t width) {
    if (t.dim() != 3 || t.size(0) != B || t.size(1) != L || t.size(2) != width)
      throw std::invalid_argument(std::string("TemporalEncoder: expected ") + what + " " +
                                  dims({B, L, width}) + " to match v " + v.shape().str() + ", got " +
                                  t.shape().str());
  };
  check("q", q, cfg.q_dim);
  check("a_prev", a_prev, cfg.action_dim);
  check("dt", dt, 1);
  return encode_tokens(
      concat({v, proprio->q(q), proprio->action(a_prev), proprio->dt(dt)}, 2));  // (B,L,token_in)
}

Tensor TemporalEncoder::encode_goal(const Tensor& v_g) const {
  if (v_g.dim() != 2 || v_g.size(1) != cfg.latent)
    throw std::invalid_argument("TemporalEncoder::encode_goal: expected v_g (B," +
                                std::to_string(cfg.latent) + "), got " + v_g.shape().str());
  const int64_t B = v_g.size(0);
  // Zeros after normalization: the goal token carries no proprioceptive information either way.
  Tensor none = Tensor::zeros({B, 1, cfg.q_dim + cfg.action_dim + 1}, v_g.dtype());
  // One token: the causal mask of the stack is trivially satisfied.
  return encode_tokens(concat({v_g.unsqueeze(1), none}, 2));  // (B,1,token_in)
}

// ---------------------------------------------------------------------------------------------- heads

Dynamics::Dynamics(const WorldModelConfig& cfg_, Rng& rng) : cfg(cfg_) {
  proprio = register_module("proprio", std::make_shared<ProprioNorm>(cfg.q_dim, cfg.action_dim));
  mlp = register_module("mlp", std::make_shared<MLP>(std::vector<int64_t>{cfg.token_in(), cfg.dynamics_hidden,
                                                                          cfg.dynamics_hidden, cfg.latent},
                                                     rng));
}

Tensor Dynamics::forward(const Tensor& z, const Tensor& q, const Tensor& dq_dt, const Tensor& dt) const {
  if (z.dim() != 2 || z.size(1) != cfg.latent)
    throw std::invalid_argument("Dynamics: expected z (B," + std::to_string(cfg.latent) + "), got " +
                                z.shape().str());
  const int64_t B = z.size(0);
  check_batch_rows("Dynamics", "q", q, B, cfg.q_dim);
  check_batch_rows("Dynamics", "dq_dt", dq_dt, B, cfg.action_dim);
  check_batch_rows("Dynamics", "dt", dt, B, 1);
  // Residual form: the MLP only has to learn the change of the latent over one step.
  return add(z, mlp->forward(concat({z, proprio->q(q), proprio->action(dq_dt), proprio->dt(dt)}, 1)));
}

ErrorHead::ErrorHead(const WorldModelConfig& cfg_, Rng& rng) : cfg(cfg_) {
  mlp = register_module("mlp", std::make_shared<MLP>(std::vector<int64_t>{3 * cfg.latent, cfg.error_hidden,
                                                                          cfg.error_hidden, cfg.error_dim},
                                                     rng));
}

Tensor ErrorHead::forward(const Tensor& z, const Tensor& z_g) const {
  if (z.dim() != 2 || z.size(1) != cfg.latent || z_g.shape() != z.shape())
    throw std::invalid_argument("ErrorHead: expected z and z_g (B," + std::to_string(cfg.latent) + "), got " +
                                z.shape().str() + " and " + z_g.shape().str());
  return mlp->forward(concat({z, z_g, sub(z, z_g)}, 1));
}

// ---------------------------------------------------------------------------------------------- model

WorldModel::WorldModel(const WorldModelConfig& cfg_, Rng& rng) : cfg(cfg_) {
  adapter = register_module("adapter", std::make_shared<VisualAdapter>(cfg, rng));
  encoder = register_module("encoder", std::make_shared<TemporalEncoder>(cfg, rng));
  dyn = register_module("dyn", std::make_shared<Dynamics>(cfg, rng));
  err = register_module("err", std::make_shared<ErrorHead>(cfg, rng));
}

namespace {
// Lets the seeded constructor lend a temporary generator to the main one; the temporary lives until the
// delegated constructor returns.
Rng& scratch_rng(Rng&& rng) { return rng; }
}  // namespace

WorldModel::WorldModel(const WorldModelConfig& cfg_, uint64_t seed)
    : WorldModel(cfg_, scratch_rng(Rng(seed))) {}

}  // namespace wm::nn
