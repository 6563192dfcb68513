#pragma once
// DINOv2 ViT-S/14 (`dinov2_vits14`) as a frozen dense-descriptor backbone, inference only.
//
// Architecture: dim 384, depth 12, 6 heads of 64, MLP 1536 with exact-erf GELU, LayerNorm eps 1e-6,
// LayerScale, qkv bias, one CLS token, no registers. A 448×448 image gives 32×32 patches of 14 px; the
// 37×37 position table the model was trained with is resampled once, at load, to 32×32 (bicubic, A = −0.75,
// align_corners false, no antialias, clamped borders). The descriptors are the final-LayerNorm patch tokens,
// L2-normalized per patch.
//
// The forward runs raw fp32 kernels (wm::gemm plus fused row loops) on buffers allocated in the constructor;
// it records no autograd history and allocates nothing per describe() call.
#include <cstdint>
#include <string>
#include <vector>

#include "core/safetensors.h"
#include "nn/backbone/backbone.h"

namespace wm::nn {

// How the 37×37 trained position table is resampled to the 32×32 grid.
enum class PosEmbedInterpolation {
  // facebookresearch/dinov2: F.interpolate(scale_factor = (32 + 0.1)/37), so the source coordinate of output
  // cell d is (d + 0.5)·(37/32.1) − 0.5.
  kOriginal,
  // Hugging Face transformers' current Dinov2Embeddings: F.interpolate(size = (32, 32)), i.e. a scale of
  // 37/32: source = (d + 0.5)·37/32 − 0.5.
  kHuggingFace,
};

struct Dinov2Options {
  PosEmbedInterpolation interpolation = PosEmbedInterpolation::kOriginal;
};

// Named weights by key with their stored shapes, as float32: a safetensors file read without Tensors (so the
// runtime links no tape), or tensors already in memory (nn/backbone/dinov2_tensors.cpp, for tests).
class WeightSource {
 public:
  virtual ~WeightSource() = default;
  virtual const std::string& path() const = 0;
  virtual bool has(const std::string& key) const = 0;
  // Only called for keys that exist; `shape` receives the stored shape.
  virtual std::vector<float> floats(const std::string& key, std::vector<int64_t>& shape) const = 0;
};

class Dinov2Backbone : public Backbone {
 public:
  static constexpr int kDim = 384, kDepth = 12, kHeads = 6, kHeadDim = 64, kMlp = 1536;
  static constexpr int kPatches = kBackboneGrid * kBackboneGrid;  // 1024
  static constexpr int kTokens = kPatches + 1;                    // CLS first
  static constexpr int kTrainGrid = 37;                           // side of the stored position table

  // Loads weights in either layout (Hugging Face `facebook/dinov2-small`, optionally with a `dinov2.` key
  // prefix, or the original `dinov2_vits14` state dict), detected from the keys. F32/F16/BF16/F64 files all
  // load. A missing or mis-shaped tensor throws std::runtime_error naming the file, the key and the shapes.
  explicit Dinov2Backbone(const std::string& safetensors_path, Dinov2Options opts = {});
  explicit Dinov2Backbone(const SafetensorsFile& weights, Dinov2Options opts = {});
  explicit Dinov2Backbone(const WeightSource& weights, Dinov2Options opts = {});

  int dim() const override { return kDim; }
  // "dinov2_vits14(pos=original) weights-fnv1a64:<16 hex>", the digest taken over the loaded fp32 weights
  // in a canonical order, so the same weights give the same identity whatever the file layout or dtype.
  std::string identity() const override { return identity_; }
  void describe(const RgbView& rgb, float* out) override;

  // The resampled position table (kTokens, kDim): row 0 is the CLS position, row 1 + gy·32 + gx the patch
  // (gy, gx). Exposed so tests can check the interpolation on its own.
  const float* position_table() const { return pos_.data(); }

 private:
  struct Block {
    std::vector<float> norm1_w, norm1_b, qkv_w, qkv_b, proj_w, proj_b, ls1;  // qkv_w (1152,384): q, k, v rows
    std::vector<float> norm2_w, norm2_b, fc1_w, fc1_b, fc2_w, fc2_b, ls2;
  };
  void load(const WeightSource& f, Dinov2Options opts);

  std::vector<float> patch_w_, patch_b_;  // patch_w_ (384, 588): the conv kernel, (c, ky, kx) per row
  std::vector<float> cls_, pos_;          // pos_ (1025, 384), already resampled
  std::vector<float> norm_w_, norm_b_;
  std::vector<Block> blocks_;
  std::string identity_;

  // Activations, allocated once.
  std::vector<float> cols_;    // (1024, 588) im2col of the normalized image
  std::vector<float> x_;       // (1025, 384) residual stream
  std::vector<float> h_;       // (1025, 384) normed tokens / attention output
  std::vector<float> qkv_;     // (1025, 1152)
  std::vector<float> scores_;  // (attn_slots_, 112, 1040) one block of attention rows per thread
  int attn_slots_ = 1;
  std::vector<float> attn_;  // (1025, 384) heads concatenated
  std::vector<float> mlp_;   // (1025, 1536)
};

// Random weights of the full architecture in Hugging Face layout (fp32), for tests and benchmarks: linear
// weights N(0, 0.02) (q/k and fc1 N(0, 0.05) so attention and GELU are non-trivial), biases N(0, 0.02),
// LayerNorm affine near (1, 0), LayerScale uniform in [0.1, 1], position table N(0, 0.5).
std::vector<NamedTensor> random_dinov2_weights(uint64_t seed);

}  // namespace wm::nn
