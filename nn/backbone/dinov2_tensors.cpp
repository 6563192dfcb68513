// The Tensor-facing parts of the DINOv2 backbone, kept out of dinov2.cpp so that loading from a file links no
// Tensor code (the runtime reads its backbone weights through core/safetensors_format.h).
#include <map>

#include "core/rng.h"
#include "nn/backbone/dinov2.h"

namespace wm::nn {

namespace {

constexpr int D = Dinov2Backbone::kDim, MLP = Dinov2Backbone::kMlp;
constexpr int PATCH = kBackbonePatch, SRC = Dinov2Backbone::kTrainGrid;

class TensorWeights final : public WeightSource {
 public:
  explicit TensorWeights(const SafetensorsFile& f) : f_(f) {}
  const std::string& path() const override { return f_.path; }
  bool has(const std::string& key) const override { return f_.has(key); }
  std::vector<float> floats(const std::string& key, std::vector<int64_t>& shape) const override {
    const Tensor& t = f_.get(key);
    shape.assign(t.shape().begin(), t.shape().end());
    return t.to_floats();
  }

 private:
  const SafetensorsFile& f_;
};

}  // namespace

Dinov2Backbone::Dinov2Backbone(const SafetensorsFile& weights, Dinov2Options opts) {
  load(TensorWeights(weights), opts);
}

std::vector<NamedTensor> random_dinov2_weights(uint64_t seed) {
  Rng rng(seed);
  std::vector<NamedTensor> w;
  auto normal = [&](const std::string& name, const Shape& shape, double mean, double std) {
    std::vector<float> v(size_t(shape.numel()));
    for (float& e : v) e = float(mean + std * rng.normal());
    w.push_back({name, Tensor::from_floats(v, shape)});
  };
  auto uniform = [&](const std::string& name, double lo, double hi) {
    std::vector<float> v(D);
    for (float& e : v) e = float(rng.uniform(lo, hi));
    w.push_back({name, Tensor::from_floats(v, {D})});
  };
  normal("embeddings.cls_token", {1, 1, D}, 0, 1);
  normal("embeddings.mask_token", {1, D}, 0, 0.02);
  normal("embeddings.position_embeddings", {1, SRC * SRC + 1, D}, 0, 0.5);
  normal("embeddings.patch_embeddings.projection.weight", {D, 3, PATCH, PATCH}, 0, 0.02);
  normal("embeddings.patch_embeddings.projection.bias", {D}, 0, 0.02);
  for (int i = 0; i < Dinov2Backbone::kDepth; ++i) {
    std::string p = "encoder.layer." + std::to_string(i) + ".";
    normal(p + "norm1.weight", {D}, 1, 0.1);
    normal(p + "norm1.bias", {D}, 0, 0.1);
    for (const char* n : {"query", "key", "value"}) {
      bool qk = n[0] != 'v';
      normal(p + "attention.attention." + n + ".weight", {D, D}, 0, qk ? 0.05 : 0.02);
      normal(p + "attention.attention." + n + ".bias", {D}, 0, 0.02);
    }
    normal(p + "attention.output.dense.weight", {D, D}, 0, 0.02);
    normal(p + "attention.output.dense.bias", {D}, 0, 0.02);
    uniform(p + "layer_scale1.lambda1", 0.1, 1.0);
    normal(p + "norm2.weight", {D}, 1, 0.1);
    normal(p + "norm2.bias", {D}, 0, 0.1);
    normal(p + "mlp.fc1.weight", {MLP, D}, 0, 0.05);
    normal(p + "mlp.fc1.bias", {MLP}, 0, 0.02);
    normal(p + "mlp.fc2.weight", {D, MLP}, 0, 0.02);
    normal(p + "mlp.fc2.bias", {D}, 0, 0.02);
    uniform(p + "layer_scale2.lambda1", 0.1, 1.0);
  }
  normal("layernorm.weight", {D}, 1, 0.1);
  normal("layernorm.bias", {D}, 0, 0.1);
  return w;
}

}  // namespace wm::nn
