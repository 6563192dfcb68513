#include "nn/vsnet.h"

#include <stdexcept>

#include "core/ops/elementwise.h"
#include "core/ops/pool.h"
#include "core/ops/reduce.h"
#include "core/ops/shape_ops.h"

namespace wm::nn {

VsNetConfig VsNetConfig::tiny() {
  VsNetConfig c;
  c.image_width = 16, c.image_height = 12;
  c.channels = {4, 6};
  c.kernels = {3, 3};
  c.strides = {2, 2};
  c.pool_h = 1, c.pool_w = 2;
  c.feature_dim = 8;
  c.hidden = {8};
  return c;
}

namespace {
[[noreturn]] void bad(const std::string& what) { throw std::invalid_argument("VsNetConfig: " + what); }
}  // namespace

void VsNetConfig::validate() const {
  if (image_width < 4 || image_height < 4 || image_width > 4096 || image_height > 4096)
    bad("image size " + std::to_string(image_width) + "x" + std::to_string(image_height) +
        " must lie in [4, 4096]");
  if (channels.empty()) bad("the trunk needs at least one convolution (channels is empty)");
  if (kernels.size() != channels.size() || strides.size() != channels.size())
    bad("channels, kernels and strides must have the same length (" + std::to_string(channels.size()) + ", " +
        std::to_string(kernels.size()) + ", " + std::to_string(strides.size()) + ")");
  for (size_t i = 0; i < channels.size(); ++i) {
    if (channels[i] < 1) bad("channels[" + std::to_string(i) + "] must be positive");
    if (kernels[i] < 1 || kernels[i] % 2 == 0) bad("kernels[" + std::to_string(i) + "] must be odd");
    if (strides[i] < 1 || strides[i] > 4) bad("strides[" + std::to_string(i) + "] must lie in [1, 4]");
  }
  if (pool_h < 1 || pool_w < 1) bad("the pooling grid must be at least 1x1");
  const auto [gh, gw] = trunk_grid();
  if (gh < pool_h || gw < pool_w)
    bad("the trunk leaves a " + std::to_string(gh) + "x" + std::to_string(gw) +
        " grid, smaller than the pooling grid " + std::to_string(pool_h) + "x" + std::to_string(pool_w));
  if (feature_dim < 1) bad("feature_dim must be positive");
  for (int64_t h : hidden)
    if (h < 1) bad("hidden widths must be positive");
  if (!(translation_unit > 0)) bad("translation_unit must be positive");
}

std::pair<int64_t, int64_t> VsNetConfig::trunk_grid() const {
  int64_t h = image_height, w = image_width;
  for (size_t i = 0; i < channels.size() && i < kernels.size() && i < strides.size(); ++i) {
    const int64_t k = kernels[i], p = kernels[i] / 2, s = strides[i];
    h = (h + 2 * p - k) / s + 1, w = (w + 2 * p - k) / s + 1;
  }
  return {h, w};
}

nlohmann::json vsnet_config_json(const VsNetConfig& c) {
  return {{"image_width", c.image_width},
          {"image_height", c.image_height},
          {"channels", c.channels},
          {"kernels", c.kernels},
          {"strides", c.strides},
          {"pool_h", c.pool_h},
          {"pool_w", c.pool_w},
          {"feature_dim", c.feature_dim},
          {"hidden", c.hidden},
          {"fuse_difference", c.fuse_difference},
          {"translation_unit", c.translation_unit}};
}

VsNetConfig vsnet_config_from_json(const nlohmann::json& j, const std::string& where) {
  VsNetConfig c;
  try {
    c.image_width = j.at("image_width").get<int64_t>();
    c.image_height = j.at("image_height").get<int64_t>();
    c.channels = j.at("channels").get<std::vector<int64_t>>();
    c.kernels = j.at("kernels").get<std::vector<int64_t>>();
    c.strides = j.at("strides").get<std::vector<int64_t>>();
    c.pool_h = j.at("pool_h").get<int64_t>();
    c.pool_w = j.at("pool_w").get<int64_t>();
    c.feature_dim = j.at("feature_dim").get<int64_t>();
    c.hidden = j.at("hidden").get<std::vector<int64_t>>();
    c.fuse_difference = j.at("fuse_difference").get<bool>();
    c.translation_unit = j.at("translation_unit").get<double>();
    c.validate();
  } catch (const std::exception& e) {
    throw std::runtime_error(where + ": malformed VSNet config: " + e.what());
  }
  return c;
}

Tensor vsnet_input(const std::vector<const uint8_t*>& images, int64_t height, int64_t width) {
  const int64_t n = int64_t(images.size()), plane = height * width;
  Tensor x = Tensor::empty({n, 3, height, width});  // x (N,3,H,W)
  float* out = x.data<float>();
  float scale[3], shift[3];
  for (int c = 0; c < 3; ++c)
    scale[c] = 1.0f / (255.0f * kVsNetStd[c]), shift[c] = -kVsNetMean[c] / kVsNetStd[c];
#pragma omp parallel for schedule(static) if (n * plane > 65536)
  for (int64_t i = 0; i < n; ++i) {
    const uint8_t* src = images[size_t(i)];
    float* dst = out + i * 3 * plane;
    for (int c = 0; c < 3; ++c)
      for (int64_t p = 0; p < plane; ++p)
        dst[c * plane + p] = float(src[c * plane + p]) * scale[c] + shift[c];
  }
  return x;
}

VsNetTrunk::VsNetTrunk(const VsNetConfig& cfg, Rng& rng) : pool_h(cfg.pool_h), pool_w(cfg.pool_w) {
  int64_t in = 3;
  for (size_t i = 0; i < cfg.channels.size(); ++i) {
    const int k = int(cfg.kernels[i]);
    convs.push_back(
        register_module("conv" + std::to_string(i),
                        std::make_shared<Conv2d>(in, cfg.channels[i], k, rng, int(cfg.strides[i]), k / 2)));
    in = cfg.channels[i];
  }
  proj =
      register_module("proj", std::make_shared<Linear>(in * cfg.pool_h * cfg.pool_w, cfg.feature_dim, rng));
}

Tensor VsNetTrunk::forward(const Tensor& x) const {
  Tensor h = x;                                               // (N,3,H,W)
  for (const auto& conv : convs) h = relu(conv->forward(h));  // (N,C_k,H_k,W_k)
  h = adaptive_avg_pool2d(h, int(pool_h), int(pool_w));       // (N,C,ph,pw)
  return relu(proj->forward(h.flatten(1)));                   // (N,C·ph·pw) -> (N,F)
}

VsNetHead::VsNetHead(const VsNetConfig& cfg, Rng& rng) {
  int64_t in = cfg.feature_dim * (cfg.fuse_difference ? 3 : 2);
  std::vector<int64_t> dims = cfg.hidden;
  dims.push_back(7);
  for (size_t i = 0; i < dims.size(); ++i) {
    layers.push_back(register_module("fc" + std::to_string(i), std::make_shared<Linear>(in, dims[i], rng)));
    in = dims[i];
  }
}

Tensor VsNetHead::forward(const Tensor& fused) const {
  Tensor h = fused;  // (P,fusion_dim)
  for (size_t i = 0; i < layers.size(); ++i) {
    h = layers[i]->forward(h);
    if (i + 1 < layers.size()) h = relu(h);
  }
  return h;  // (P,7)
}

VsNet::VsNet(const VsNetConfig& config, uint64_t seed) : cfg(config) {
  cfg.validate();
  Rng rng(seed);
  trunk = register_module("trunk", std::make_shared<VsNetTrunk>(cfg, rng));
  mlp = register_module("head", std::make_shared<VsNetHead>(cfg, rng));
}

Tensor VsNet::features(const Tensor& images) const {
  if (images.dim() != 4 || images.size(1) != 3 || images.size(2) != cfg.image_height ||
      images.size(3) != cfg.image_width)
    throw std::invalid_argument("VsNet::features: expected images (N,3," + std::to_string(cfg.image_height) +
                                "," + std::to_string(cfg.image_width) + "), got " + images.shape().str());
  return trunk->forward(images);
}

VsNetOutput VsNet::head(const Tensor& current, const Tensor& goal) const {
  if (current.dim() != 2 || current.shape() != goal.shape() || current.size(1) != cfg.feature_dim)
    throw std::invalid_argument("VsNet::head: expected current and goal features (P," +
                                std::to_string(cfg.feature_dim) + "), got " + current.shape().str() +
                                " and " + goal.shape().str());
  std::vector<Tensor> parts{current, goal};                      // (P,F) each
  if (cfg.fuse_difference) parts.push_back(sub(current, goal));  // (P,F)
  const Tensor out = mlp->forward(concat(parts, 1));             // (P,7)
  VsNetOutput o;
  o.t = out.narrow(1, 0, 3);                                          // (P,3)
  const Tensor raw = out.narrow(1, 3, 4);                             // (P,4)
  const Tensor norm = sqrt(add(sum(square(raw), {1}, true), 1e-12));  // (P,1)
  o.q = div(raw, norm);                                               // (P,4)
  return o;
}

VsNetOutput VsNet::forward(const Tensor& current, const Tensor& goal) const {
  return head(features(current), features(goal));
}

}  // namespace wm::nn
