#include "deploy/runtime/frozen_model.h"

#include <omp.h>

#include <algorithm>
#include <cstring>
#include <map>
#include <set>
#include <stdexcept>

#include "core/safetensors_format.h"
#include "nn/inference/kernels.h"

namespace wm::deploy {

namespace inf = nn::inference;

namespace {

constexpr int64_t kAlign = 16;  // floats: every weight starts on a 64-byte boundary
constexpr float kNormEps = 1e-5f;

std::string shape_str(const std::vector<int64_t>& s) {
  std::string out = "(";
  for (size_t i = 0; i < s.size(); ++i) {
    if (i) out += ',';
    out += std::to_string(s[i]);
  }
  return out + ")";
}

// Hands out the file's tensors by name and expected shape, remembering which were taken.
class Binder {
 public:
  Binder(const std::string& path,
         const std::map<std::string, std::pair<const float*, std::vector<int64_t>>>& t)
      : path_(path), tensors_(t) {}
  const float* take(const std::string& name, const std::vector<int64_t>& shape) {
    auto it = tensors_.find(name);
    if (it == tensors_.end()) {
      missing_.push_back(name);
      return nullptr;
    }
    taken_.insert(name);
    if (it->second.second != shape) {  // nullptr: nothing may read a mis-shaped tensor; finish() reports it
      problems_.push_back("tensor '" + name + "' has shape " + shape_str(it->second.second) + ", expected " +
                          shape_str(shape));
      return nullptr;
    }
    return it->second.first;
  }
  FrozenLinear linear(const std::string& name, int64_t in, int64_t out) {
    const float* w = take(name + ".weight", {out, in});
    const float* b = take(name + ".bias", {out});
    return w && b ? FrozenLinear(w, true, b, in, out) : FrozenLinear();
  }
  FrozenNorm norm(const std::string& name, int64_t dim) {
    return {take(name + ".weight", {dim}), take(name + ".bias", {dim})};
  }
  FrozenProprio proprio(const std::string& name, int64_t q_dim, int64_t a_dim) {
    return {take(name + ".q_mean", {q_dim}), take(name + ".q_scale", {q_dim}),
            take(name + ".action_scale", {a_dim}), take(name + ".dt_mean", {1}),
            take(name + ".dt_scale", {1})};
  }
  FrozenStack stack(const std::string& name, int layers, int64_t D, int64_t ff, int heads, bool causal) {
    FrozenStack s;
    s.heads = heads, s.causal = causal;
    for (int i = 0; i < layers; ++i) {
      const std::string p = name + "." + std::to_string(i) + ".";
      s.blocks.push_back({norm(p + "norm1", D), norm(p + "norm2", D), linear(p + "attn.qkv", D, 3 * D),
                          linear(p + "attn.out", D, D), linear(p + "ff1", D, ff), linear(p + "ff2", ff, D)});
    }
    return s;
  }
  std::vector<FrozenLinear> mlp(const std::string& name, const std::vector<int64_t>& dims) {
    std::vector<FrozenLinear> out;
    for (size_t i = 0; i + 1 < dims.size(); ++i)
      out.push_back(linear(name + "." + std::to_string(i), dims[i], dims[i + 1]));
    return out;
  }
  // Throws one error listing every problem: wrong shapes, missing and unexpected tensors.
  void finish(const std::set<std::string>& also_used) const {
    std::vector<std::string> problems = problems_;
    auto list = [](const std::vector<std::string>& names) {
      std::string s;
      for (size_t i = 0; i < names.size() && i < 12; ++i) s += (i ? ", '" : "'") + names[i] + "'";
      if (names.size() > 12) s += " and " + std::to_string(names.size() - 12) + " more";
      return s;
    };
    if (!missing_.empty()) problems.push_back("missing tensors: " + list(missing_));
    std::vector<std::string> unexpected;
    for (const auto& [name, t] : tensors_)
      if (!taken_.count(name) && !also_used.count(name)) unexpected.push_back(name);
    if (!unexpected.empty()) problems.push_back("unexpected tensors: " + list(unexpected));
    if (problems.empty()) return;
    std::string msg = path_ + ": does not fit the model configuration in its metadata: ";
    for (size_t i = 0; i < problems.size(); ++i) msg += (i ? "; " : "") + problems[i];
    throw std::runtime_error(msg);
  }

 private:
  std::string path_;
  const std::map<std::string, std::pair<const float*, std::vector<int64_t>>>& tensors_;
  std::set<std::string> taken_;
  std::vector<std::string> missing_, problems_;
};

int64_t conv3_out(int64_t s, int stride) { return (s - 1) / stride + 1; }

}  // namespace

// ---------------------------------------------------------------------------------------------- loading

FrozenModel::FrozenModel(const std::string& path) {
  const SafetensorsReader reader(path);
  info_ = parse_model_metadata(reader.metadata(), path);

  // One arena for every float weight; the channel map's float64 variance on its own.
  int64_t total = 0;
  for (const SafetensorsEntry& e : reader.entries()) {
    if (e.name == "channel_map.variance") continue;
    if (e.dtype->kind != SafetensorsKind::F32)
      throw std::runtime_error(path + ": tensor '" + e.name + "' is " + e.dtype->name + ", expected F32");
    total += (e.numel() + kAlign - 1) / kAlign * kAlign;
  }
  arena_.assign(size_t(total), 0.0f);
  ModelChecksum sum;
  std::map<std::string, std::pair<const float*, std::vector<int64_t>>> tensors;
  std::vector<double> variance;
  int64_t at = 0;
  for (const SafetensorsEntry& e : reader.entries()) {
    const uint64_t bytes = e.end - e.begin;
    if (e.name == "channel_map.variance") {
      if (e.dtype->kind != SafetensorsKind::F64)
        throw std::runtime_error(path + ": tensor 'channel_map.variance' is " + e.dtype->name +
                                 ", expected F64");
      variance.resize(size_t(e.numel()));
      reader.read(e, variance.data());
      sum.tensor(e.name, e.dtype->name, e.shape, variance.data(), bytes);
      continue;
    }
    float* dst = arena_.data() + at;
    reader.read(e, dst);
    sum.tensor(e.name, e.dtype->name, e.shape, dst, bytes);
    tensors[e.name] = {dst, e.shape};
    at += (e.numel() + kAlign - 1) / kAlign * kAlign;
  }
  sum.metadata(reader.metadata());
  auto stored = reader.metadata().find("checksum");
  if (stored == reader.metadata().end()) throw std::runtime_error(path + ": no 'checksum' metadata");
  checksum_ = sum.hex();
  if (stored->second != checksum_)
    throw std::runtime_error(path + ": checksum mismatch: the file says " + stored->second +
                             ", its content gives " + checksum_ + " (corrupt, truncated or edited)");

  const nn::WorldModelConfig& m = info_.world_model;
  const nn::PolicyConfig& p = info_.policy;
  const int64_t D = m.latent;
  Binder bind(path, tensors);

  // Channel map: 32 components of the backbone's descriptors.
  const float* cm_mean = nullptr;
  const float* cm_comp = nullptr;
  {
    auto it = tensors.find("channel_map.mean");
    const int64_t dim = it == tensors.end() || it->second.second.size() != 1 ? 0 : it->second.second[0];
    cm_mean = bind.take("channel_map.mean", {dim});
    cm_comp = bind.take("channel_map.components", {kAdapterChannels, dim});
    channel_map_.dim = int(dim);
    if (variance.size() != size_t(kAdapterChannels))
      throw std::runtime_error(path + ": channel_map.variance must hold " + std::to_string(kAdapterChannels) +
                               " values (missing or of the wrong shape)");
    channel_map_.variance = variance;
    if (cm_mean && cm_comp) {
      channel_map_.mean.assign(cm_mean, cm_mean + dim);
      channel_map_.components.assign(cm_comp, cm_comp + kAdapterChannels * dim);
    }
  }

  // Adapter.
  const std::string a = "world_model.adapter.";
  const int64_t n_anchor = m.in_channels * m.pool * m.pool;
  if (const float* anchor = bind.take(a + "anchor_proj", {n_anchor, D}))
    anchor_proj_ = FrozenLinear(anchor, false, nullptr, n_anchor, D);
  int64_t c = m.in_channels, s = m.image_size;
  adapter_floats_ = c * s * s;
  for (size_t i = 0; i < m.adapter_widths.size(); ++i) {
    const std::string k = std::to_string(i + 1);
    const int64_t w = m.adapter_widths[i];
    dw_.push_back(
        {bind.take(a + "dw" + k + ".weight", {c, 1, 3, 3}), bind.take(a + "dw" + k + ".bias", {c}), c, c});
    s = conv3_out(s, i == 0 ? 1 : 2);
    adapter_floats_ = std::max(adapter_floats_, c * s * s);
    pw_.push_back(
        {bind.take(a + "pw" + k + ".weight", {w, c, 1, 1}), bind.take(a + "pw" + k + ".bias", {w}), c, w});
    gn_.push_back(bind.norm(a + "gn" + k, w));
    c = w;
    adapter_floats_ = std::max(adapter_floats_, c * s * s);
  }
  adapter_proj_ = bind.linear(a + "proj", c * s * s, D);
  adapter_norm_ = bind.norm(a + "norm", D);
  if (m.mask_moments) adapter_moments_ = bind.linear(a + "moments", nn::MaskMoments::kFeatures, D);

  // Encoder, dynamics, error head.
  const std::string e = "world_model.encoder.";
  enc_proprio_ = bind.proprio(e + "proprio", m.q_dim, m.action_dim);
  tok_ = bind.linear(e + "tok", m.token_in(), D);
  enc_pos_ = bind.take(e + "pos.weight", {1, m.tokens(), D});
  enc_stack_ = bind.stack(e + "layers", m.layers, D, m.ff, m.heads, true);
  enc_norm_ = bind.norm(e + "norm", D);
  dyn_proprio_ = bind.proprio("world_model.dyn.proprio", m.q_dim, m.action_dim);
  dyn_mlp_ = bind.mlp("world_model.dyn.mlp", {m.token_in(), m.dynamics_hidden, m.dynamics_hidden, D});
  err_mlp_ = bind.mlp("world_model.err.mlp", {3 * D, m.error_hidden, m.error_hidden, m.error_dim});

  // Policy.
  p_z_ = bind.linear("policy.p_z", D, D);
  p_g_ = bind.linear("policy.p_g", D, D);
  p_e_ = bind.linear("policy.p_e", D, D);
  p_q_ = bind.linear("policy.p_q", p.q_dim, D);
  pol_pos_ = bind.take("policy.pos.weight", {1, p.tokens(), D});
  pol_stack_ = bind.stack("policy.layers", p.layers, D, p.ff, p.heads, false);
  pol_norm_ = bind.norm("policy.norm", D);
  head_ = bind.linear("policy.head", D, p.action_dim);
  pol_proprio_ = bind.proprio("policy.proprio", p.q_dim, p.action_dim);
  bind.finish({"channel_map.variance"});

  if (p.q_dim != m.q_dim || p.action_dim != m.action_dim)
    throw std::runtime_error(path + ": policy and world model disagree on q_dim or action_dim");
  max_tokens_ = std::max(m.tokens(), p.tokens());
  max_width_ = std::max({3 * D, m.ff, p.ff, m.token_in()});
  mlp_width_ = std::max({3 * D, m.token_in(), m.dynamics_hidden, m.error_hidden, D});
}

int64_t FrozenModel::input_floats() const {
  const nn::WorldModelConfig& m = info_.world_model;
  return m.in_channels * m.image_size * m.image_size;
}

InferenceWorkspace::InferenceWorkspace(const FrozenModel& model) {
  const int64_t D = model.latent(), L = model.max_tokens_, W = model.max_width_;
  const nn::WorldModelConfig& m = model.info_.world_model;
  ping.assign(size_t(model.adapter_floats_), 0.0f);
  pong.assign(size_t(model.adapter_floats_), 0.0f);
  pooled.assign(size_t(m.in_channels * m.pool * m.pool), 0.0f);
  anchor.assign(size_t(D), 0.0f);
  moments.assign(size_t(nn::MaskMoments::kFeatures), 0.0f);
  x.assign(size_t(L * D), 0.0f);
  h.assign(size_t(L * D), 0.0f);
  qkv.assign(size_t(L * 3 * D), 0.0f);
  attn.assign(size_t(L * D), 0.0f);
  ff.assign(size_t(L * W), 0.0f);
  scores.assign(size_t(L * std::max(model.enc_stack_.heads, model.pol_stack_.heads)), 0.0f);  // per head
  tokens.assign(size_t(L * std::max(m.token_in(), D)), 0.0f);
  mlp_in.assign(size_t(model.mlp_width_), 0.0f);
  mlp_a.assign(size_t(model.mlp_width_), 0.0f);
  mlp_b.assign(size_t(model.mlp_width_), 0.0f);
}

// ---------------------------------------------------------------------------------------------- forward

void FrozenModel::adapt(const float* input, float* v, InferenceWorkspace& ws) const {
  const nn::WorldModelConfig& m = info_.world_model;
  const int64_t D = m.latent;
  // Anchor: fixed projection of the pooled input. pooled (C·p²) · anchor_proj (C·p², D)
  inf::adaptive_avg_pool(input, m.in_channels, m.image_size, m.pool, ws.pooled.data());
  anchor_proj_.forward(ws.pooled.data(), 1, ws.anchor.data());
  // Residual: depthwise → pointwise → GroupNorm+GELU per stage, ping-ponging between two buffers.
  const float* x = input;
  int64_t s = m.image_size;
  for (size_t i = 0; i < dw_.size(); ++i) {
    const int stride = i == 0 ? 1 : 2;
    inf::depthwise_conv3x3(x, dw_[i].in, s, stride, dw_[i].w, dw_[i].b, ws.ping.data());
    s = conv3_out(s, stride);
    inf::pointwise_conv(ws.ping.data(), pw_[i].in, s * s, pw_[i].w, pw_[i].b, pw_[i].out, ws.pong.data());
    inf::group_norm_gelu(ws.pong.data(), pw_[i].out, s * s, m.groups, gn_[i].w, gn_[i].b, kNormEps,
                         ws.pong.data());
    x = ws.pong.data();
  }
  adapter_proj_.forward(x, 1, v);
  inf::add_inplace(v, ws.anchor.data(), D);
  inf::layer_norm(v, 1, D, adapter_norm_.w, adapter_norm_.b, kNormEps, v);
  if (m.mask_moments) {  // v += moments(shape summary of the last channel), as nn::VisualAdapter
    inf::mask_moments(input + (m.in_channels - 1) * m.image_size * m.image_size, m.image_size,
                      ws.moments.data());
    adapter_moments_.forward(ws.moments.data(), 1, ws.anchor.data());
    inf::add_inplace(v, ws.anchor.data(), D);
  }
}

void FrozenModel::run_stack(const FrozenStack& stack, float* x, int64_t L, int64_t keep,
                            InferenceWorkspace& ws) const {
  if (stack.blocks.empty()) return;  // no layers: the identity (the first norm below reads block 0)
  const int64_t D = latent();
  // One thread team for the whole stack: the five products of each layer share out their weight panels
  // without a fork/join each (≈ 80 per cycle otherwise), and the attention its heads; the small row-wise
  // steps run on one thread between the barriers. Seven barriers a layer: GELU is applied by each thread to
  // the ff1 panels it computed, and a layer's last residual add shares its single with the next layer's
  // first norm.
#pragma omp parallel if (omp_get_max_threads() > 1 && !omp_in_parallel())
  {
#pragma omp single
    inf::layer_norm(x, L, D, stack.blocks[0].norm1.w, stack.blocks[0].norm1.b, kNormEps, ws.h.data());
    for (size_t i = 0; i < stack.blocks.size(); ++i) {
      const FrozenBlock& b = stack.blocks[i];
      const bool last = i + 1 == stack.blocks.size();
      // The last layer computes only row `keep`: every other row's output is discarded.
      const int64_t r0 = last ? keep : 0, rows = last ? 1 : L;
      float* xr = x + r0 * D;
      b.qkv.forward_team(ws.h.data(), L, ws.qkv.data());
      // The heads are independent: shared out between the threads (each head its own scores scratch).
#pragma omp for schedule(static)
      for (int h = 0; h < stack.heads; ++h)
        inf::self_attention(ws.qkv.data(), L, D, stack.heads, stack.causal, r0, r0 + rows, ws.attn.data(),
                            ws.scores.data() + int64_t(h) * L, h, h + 1);
      b.out.forward_team(ws.attn.data(), rows, ws.h.data());
#pragma omp single
      {
        inf::add_inplace(xr, ws.h.data(), rows * D);
        inf::layer_norm(xr, rows, D, b.norm2.w, b.norm2.b, kNormEps, ws.h.data());
      }
      b.ff1.forward_team(ws.h.data(), rows, ws.ff.data(), /*gelu=*/true);
      b.ff2.forward_team(ws.ff.data(), rows, ws.h.data());
#pragma omp single
      {
        inf::add_inplace(xr, ws.h.data(), rows * D);
        if (!last) {
          const FrozenBlock& next = stack.blocks[i + 1];
          inf::layer_norm(x, L, D, next.norm1.w, next.norm1.b, kNormEps, ws.h.data());
        }
      }
    }
  }
}

void FrozenModel::run_mlp(const std::vector<FrozenLinear>& layers, const float* in, float* out,
                          InferenceWorkspace& ws) const {
  const float* x = in;
  for (size_t i = 0; i < layers.size(); ++i) {
    const bool last = i + 1 == layers.size();
    float* y = last ? out : (i % 2 == 0 ? ws.mlp_a.data() : ws.mlp_b.data());
    layers[i].forward(x, 1, y);
    if (!last) inf::gelu_inplace(y, layers[i].out());
    x = y;
  }
}

void FrozenModel::encode_tokens(int64_t L, float* z, InferenceWorkspace& ws) const {
  const int64_t D = latent();
  // tokens (L, token_in) -> x (L, D) + pos[0:L]
  tok_.forward(ws.tokens.data(), L, ws.x.data());
  inf::add_inplace(ws.x.data(), enc_pos_, L * D);
  run_stack(enc_stack_, ws.x.data(), L, L - 1, ws);
  inf::layer_norm(ws.x.data() + (L - 1) * D, 1, D, enc_norm_.w, enc_norm_.b, kNormEps, z);
}

void FrozenModel::encode(const float* v, const float* q, const float* a_prev, const float* dt, int64_t L,
                         float* z, InferenceWorkspace& ws) const {
  const nn::WorldModelConfig& m = info_.world_model;
  if (L < 1 || L > m.tokens())
    throw std::invalid_argument("FrozenModel::encode: " + std::to_string(L) + " tokens, expected 1.." +
                                std::to_string(m.tokens()));
  const int64_t D = m.latent, T = m.token_in(), Q = m.q_dim, A = m.action_dim;
  const FrozenProprio& n = enc_proprio_;
  for (int64_t t = 0; t < L; ++t) {  // token [v, norm(q), norm(a_prev), norm(dt)]
    float* row = ws.tokens.data() + t * T;
    std::copy(v + t * D, v + (t + 1) * D, row);
    for (int64_t j = 0; j < Q; ++j) row[D + j] = (q[t * Q + j] - n.q_mean[j]) * n.q_scale[j];
    for (int64_t j = 0; j < A; ++j) row[D + Q + j] = a_prev[t * A + j] * n.action_scale[j];
    row[D + Q + A] = (dt[t] - n.dt_mean[0]) * n.dt_scale[0];
  }
  encode_tokens(L, z, ws);
}

void FrozenModel::encode_goal(const float* v_g, float* z_g, InferenceWorkspace& ws) const {
  const int64_t D = latent(), T = info_.world_model.token_in();
  // One token whose proprio fields are zeros after normalization, as nn::TemporalEncoder::encode_goal.
  std::copy(v_g, v_g + D, ws.tokens.data());
  std::fill(ws.tokens.data() + D, ws.tokens.data() + T, 0.0f);
  encode_tokens(1, z_g, ws);
}

void FrozenModel::predict_error(const float* z, const float* z_g, float* e, InferenceWorkspace& ws) const {
  const int64_t D = latent();
  float* in = ws.mlp_in.data();  // [z, z_g, z − z_g]
  for (int64_t i = 0; i < D; ++i) in[i] = z[i], in[D + i] = z_g[i], in[2 * D + i] = z[i] - z_g[i];
  run_mlp(err_mlp_, in, e, ws);
}

void FrozenModel::predict_next(const float* z, const float* q, const float* dq_dt, float dt, float* z_next,
                               InferenceWorkspace& ws) const {
  const nn::WorldModelConfig& m = info_.world_model;
  const int64_t D = m.latent, Q = m.q_dim, A = m.action_dim;
  const FrozenProprio& n = dyn_proprio_;
  float* in = ws.mlp_in.data();  // [z, norm(q), norm(q̇Δt), norm(Δt)]
  std::copy(z, z + D, in);
  for (int64_t j = 0; j < Q; ++j) in[D + j] = (q[j] - n.q_mean[j]) * n.q_scale[j];
  for (int64_t j = 0; j < A; ++j) in[D + Q + j] = dq_dt[j] * n.action_scale[j];
  in[D + Q + A] = (dt - n.dt_mean[0]) * n.dt_scale[0];
  run_mlp(dyn_mlp_, in, z_next, ws);
  inf::add_inplace(z_next, z, D);  // residual form
}

void FrozenModel::act(const float* z, const float* z_g, const float* q_hist, float* action,
                      InferenceWorkspace& ws) const {
  const nn::PolicyConfig& p = info_.policy;
  const int64_t D = p.latent, H = p.history_tokens(), Q = p.q_dim, L = p.tokens();
  const FrozenProprio& n = pol_proprio_;
  float* x = ws.x.data();
  // tokens (3 + H, D): p_z(z), p_g(z_g), p_e(z − z_g), p_q(norm(q)) per history step
  float* diff = ws.mlp_in.data();
  for (int64_t i = 0; i < D; ++i) diff[i] = z[i] - z_g[i];
  p_z_.forward(z, 1, x);
  p_g_.forward(z_g, 1, x + D);
  p_e_.forward(diff, 1, x + 2 * D);
  float* qn = ws.tokens.data();
  for (int64_t t = 0; t < H; ++t)
    for (int64_t j = 0; j < Q; ++j) qn[t * Q + j] = (q_hist[t * Q + j] - n.q_mean[j]) * n.q_scale[j];
  p_q_.forward(qn, H, x + 3 * D);
  inf::add_inplace(x, pol_pos_, L * D);
  run_stack(pol_stack_, x, L, 0, ws);
  inf::layer_norm(x, 1, D, pol_norm_.w, pol_norm_.b, kNormEps, ws.h.data());
  head_.forward(ws.h.data(), 1, action);
  for (int64_t j = 0; j < p.action_dim; ++j) action[j] /= n.action_scale[j];  // back to rad/s
}

}  // namespace wm::deploy
