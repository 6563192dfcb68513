#pragma once
// VSNet-E2H (paper §IV-B, SPEC §9): a Siamese AlexNet-style regressor of the relative TCP pose from the
// current and the desired (goal) RGB image. One convolutional trunk (strided Conv2d + ReLU, adaptive
// average pooling to a small grid, a linear projection) is applied to both images; the two feature vectors
// are fused (concatenated, optionally with their difference) and an MLP regresses 7 numbers: the
// translation of the goal TCP frame in the current TCP frame (3, in units of `translation_unit` metres) and
// a unit quaternion (4, w x y z; normalized in the forward).
//
// Parameter names: trunk.conv{k}.{weight,bias}, trunk.proj.{weight,bias}, head.fc{k}.{weight,bias}.
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "core/rng.h"
#include "nn/layers.h"

namespace wm::nn {

struct VsNetConfig {
  int64_t image_width = 128, image_height = 96;  // the network's input size (frames are downscaled to it)
  // Trunk: one Conv2d (padding kernel/2) + ReLU per entry.
  std::vector<int64_t> channels{24, 48, 64, 96, 128};
  std::vector<int64_t> kernels{5, 3, 3, 3, 3};
  std::vector<int64_t> strides{2, 2, 2, 2, 1};
  int64_t pool_h = 3, pool_w = 4;         // adaptive average pooling grid before the projection
  int64_t feature_dim = 256;              // trunk output per image
  std::vector<int64_t> hidden{256, 128};  // fusion MLP hidden widths (ReLU between layers)
  bool fuse_difference = true;            // fuse [f_c, f_g, f_c − f_g] instead of [f_c, f_g]
  double translation_unit = 0.1;          // metres per output unit of the translation

  // A few thousand parameters on 16×12 images, for gradient checks and seconds-long tests.
  static VsNetConfig tiny();
  // Throws std::invalid_argument naming the first inconsistent field.
  void validate() const;
  // The trunk's output grid for the configured input (before pooling).
  std::pair<int64_t, int64_t> trunk_grid() const;
};

// Every field as JSON (what a weights file stores to rebuild the network), and back; reading requires
// every key and throws std::runtime_error "<where>: malformed VSNet config: …".
nlohmann::json vsnet_config_json(const VsNetConfig& cfg);
VsNetConfig vsnet_config_from_json(const nlohmann::json& j, const std::string& where);

// The input normalization: RGB in [0, 255] → (v/255 − mean_c) / std_c with the ImageNet statistics.
inline constexpr float kVsNetMean[3] = {0.485f, 0.456f, 0.406f};
inline constexpr float kVsNetStd[3] = {0.229f, 0.224f, 0.225f};
// images: N pointers to (3,H,W) uint8 planes (channel-major RGB) -> float32 (N,3,H,W), normalized.
Tensor vsnet_input(const std::vector<const uint8_t*>& images, int64_t height, int64_t width);

struct VsNetOutput {
  Tensor t;  // (P,3) translation in translation_unit
  Tensor q;  // (P,4) unit quaternion w x y z
};

class VsNetTrunk : public Module {
 public:
  VsNetTrunk(const VsNetConfig& cfg, Rng& rng);
  Tensor forward(const Tensor& x) const;  // x (N,3,H,W) -> (N,feature_dim)
  std::vector<std::shared_ptr<Conv2d>> convs;
  std::shared_ptr<Linear> proj;
  int64_t pool_h, pool_w;
};

class VsNetHead : public Module {
 public:
  VsNetHead(const VsNetConfig& cfg, Rng& rng);
  Tensor forward(const Tensor& fused) const;  // fused (P,fusion_dim) -> (P,7) raw outputs
  std::vector<std::shared_ptr<Linear>> layers;
};

class VsNet : public Module {
 public:
  VsNet(const VsNetConfig& cfg, uint64_t seed);

  // images (N,3,H,W) normalized (vsnet_input) -> features (N,feature_dim).
  Tensor features(const Tensor& images) const;
  // Current and goal features, both (P,feature_dim) -> pose. The quaternion is normalized here.
  VsNetOutput head(const Tensor& current, const Tensor& goal) const;
  // head(features(current), features(goal)) for paired images (P,3,H,W).
  VsNetOutput forward(const Tensor& current, const Tensor& goal) const;

  VsNetConfig cfg;
  std::shared_ptr<VsNetTrunk> trunk;
  std::shared_ptr<VsNetHead> mlp;
};

}  // namespace wm::nn
