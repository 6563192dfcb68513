#include "nn/backbone/dinov2.h"

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <stdexcept>

#include "core/fnv1a.h"
#include "core/gemm.h"
#include "core/parallel.h"
#include "core/rng.h"
#include "core/safetensors_format.h"
#include "core/simd_math.h"

namespace wm::nn {

namespace {

constexpr int D = Dinov2Backbone::kDim, T = Dinov2Backbone::kTokens, P = Dinov2Backbone::kPatches;
constexpr int QKV = 3 * D, MLP = Dinov2Backbone::kMlp, HD = Dinov2Backbone::kHeadDim;
constexpr int PATCH = kBackbonePatch, GRID = kBackboneGrid, KCOL = 3 * PATCH * PATCH;  // 588
constexpr int SRC = Dinov2Backbone::kTrainGrid;                                        // 37
// Score rows are padded to a multiple of 16 floats so every row starts 64-byte aligned.
constexpr int LDS = (T + 15) / 16 * 16;
constexpr float kLnEps = 1e-6f;
// Attention work items: row blocks of RB queries (a multiple of the GEMM micro-kernel's 14 rows) per head.
constexpr int RB = 112, NRB = (T + RB - 1) / RB, kItems = Dinov2Backbone::kHeads * NRB;

// Reads tensors of one layout, checking each one's shape.
struct Reader {
  const WeightSource& f;
  std::string prefix;
  const char* layout;

  std::vector<float> get(const std::string& key, const Shape& expected) const {
    std::string k = prefix + key;
    if (!f.has(k))
      throw std::runtime_error(f.path() + ": missing tensor '" + k + "' (DINOv2 ViT-S/14, " + layout +
                               " layout)");
    std::vector<int64_t> shape;
    std::vector<float> v = f.floats(k, shape);
    if (Shape(shape) != expected)
      throw std::runtime_error(f.path() + ": tensor '" + k + "' has shape " + Shape(shape).str() +
                               ", expected " + expected.str() + " (DINOv2 ViT-S/14)");
    return v;
  }
};

// A safetensors file, each tensor read on demand and widened to float32.
class FileWeights final : public WeightSource {
 public:
  explicit FileWeights(const std::string& path) : reader_(path) {}
  const std::string& path() const override { return reader_.path(); }
  bool has(const std::string& key) const override { return reader_.find(key) != nullptr; }
  std::vector<float> floats(const std::string& key, std::vector<int64_t>& shape) const override {
    const SafetensorsEntry& e = *reader_.find(key);
    shape = e.shape;
    const int64_t n = e.numel();
    std::vector<float> out(static_cast<size_t>(n));
    std::vector<uint8_t> raw(e.end - e.begin);
    reader_.read(e, raw.data());
    switch (e.dtype->kind) {
      case SafetensorsKind::F32:
        std::memcpy(out.data(), raw.data(), raw.size());
        break;
      case SafetensorsKind::F64:
        for (int64_t i = 0; i < n; ++i) {
          double d;
          std::memcpy(&d, raw.data() + 8 * i, 8);
          out[size_t(i)] = float(d);
        }
        break;
      case SafetensorsKind::F16:
      case SafetensorsKind::BF16:
        for (int64_t i = 0; i < n; ++i) {
          uint16_t h;
          std::memcpy(&h, raw.data() + 2 * i, 2);
          out[size_t(i)] = e.dtype->kind == SafetensorsKind::F16 ? half_to_float(h) : bf16_to_float(h);
        }
        break;
      default:
        throw std::runtime_error(reader_.path() + ": tensor '" + key + "' is " + e.dtype->name +
                                 ", expected a floating-point dtype");
    }
    return out;
  }

 private:
  SafetensorsReader reader_;
};

void append(std::vector<float>& dst, const std::vector<float>& src) {
  dst.insert(dst.end(), src.begin(), src.end());
}

// Bicubic convolution weights (A = -0.75) for fractional offset t, taps at -1, 0, 1, 2.
void cubic_weights(double t, double w[4]) {
  const double A = -0.75;
  auto conv1 = [A](double x) { return ((A + 2) * x - (A + 3)) * x * x + 1; };
  auto conv2 = [A](double x) { return ((A * x - 5 * A) * x + 8 * A) * x - 4 * A; };
  w[0] = conv2(t + 1);
  w[1] = conv1(t);
  w[2] = conv1(1 - t);
  w[3] = conv2(2 - t);
}

// Resamples the (37·37, D) patch positions to (32·32, D) as F.interpolate(mode="bicubic",
// align_corners=False) does: output cell d reads source coordinate (d + 0.5)·scale − 0.5, taps beyond the
// border are clamped. `scale` is rounded to float as torch rounds it for fp32 input; the rest runs in double
// and rounds once, which is closer to the exact resampling than torch's own fp32 kernel (whose cubic weights
// lose a few ulp to cancellation: the two differ by ~2e-6 relative, as torch fp32 and fp64 do).
void resample_positions(const float* src, float* dst, float scale) {
  int iy[GRID][4];
  double wy[GRID][4];
  for (int o = 0; o < GRID; ++o) {
    double real = double(scale) * (o + 0.5) - 0.5;
    double fl = std::floor(real);
    cubic_weights(real - fl, wy[o]);
    for (int k = 0; k < 4; ++k) iy[o][k] = std::clamp(int(fl) - 1 + k, 0, SRC - 1);
  }
  // The grid is square, so the x taps equal the y taps.
  for (int oy = 0; oy < GRID; ++oy)
    for (int ox = 0; ox < GRID; ++ox) {
      float* out = dst + (oy * GRID + ox) * D;
      for (int c = 0; c < D; ++c) {
        double acc = 0;
        for (int ky = 0; ky < 4; ++ky) {
          const float* row = src + iy[oy][ky] * SRC * D;
          double r = 0;
          for (int kx = 0; kx < 4; ++kx) r += wy[ox][kx] * row[iy[ox][kx] * D + c];
          acc += wy[oy][ky] * r;
        }
        out[c] = float(acc);
      }
    }
}

// out (rows, D) = LayerNorm(in (rows, D)) with affine (w, b), packed rows.
void layer_norm(const float* in, float* out, int64_t rows, const float* w, const float* b) {
  parallel_for(rows, rows * D * 8, [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      const float* x = in + r * D;
      float* y = out + r * D;
      float s = 0;
#pragma omp simd reduction(+ : s)
      for (int c = 0; c < D; ++c) s += x[c];
      float mean = s / D, v = 0;
#pragma omp simd reduction(+ : v)
      for (int c = 0; c < D; ++c) v += (x[c] - mean) * (x[c] - mean);
      float inv = 1.0f / std::sqrt(v / D + kLnEps);
      WM_SIMD
      for (int c = 0; c < D; ++c) y[c] = (x[c] - mean) * inv * w[c] + b[c];
    }
  });
}

// C (M,N) = A (M,K) · Wᵀ for a Linear weight W (N,K), all row-major with packed rows.
void linear(int64_t M, int64_t N, int64_t K, const float* A, const float* W, float* C) {
  gemm::sgemm(M, N, K, 1.0f, A, K, 1, W, 1, K, 0.0f, C, N, 1);
}

// x (T,D) += ls ⊙ (y (T,D) + bias), the LayerScale'd residual update.
void residual(float* x, const float* y, const float* bias, const float* ls) {
  parallel_for(T, int64_t(T) * D, [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      float* xr = x + r * D;
      const float* yr = y + r * D;
      WM_SIMD
      for (int c = 0; c < D; ++c) xr[c] += ls[c] * (yr[c] + bias[c]);
    }
  });
}

}  // namespace

Dinov2Backbone::Dinov2Backbone(const std::string& safetensors_path, Dinov2Options opts) {
  load(FileWeights(safetensors_path), opts);
}

Dinov2Backbone::Dinov2Backbone(const WeightSource& weights, Dinov2Options opts) { load(weights, opts); }

void Dinov2Backbone::load(const WeightSource& f, Dinov2Options opts) {
  // Layout detection. Keys outside the chosen layout (mask_token, a classification head, the other layout's
  // names, ...) are ignored: inference never reads them. mask_token in particular is only used for masked
  // pre-training, so files without it load too.
  bool hf = false;
  std::string prefix;
  if (f.has("embeddings.cls_token")) {
    hf = true;
  } else if (f.has("dinov2.embeddings.cls_token")) {
    hf = true;
    prefix = "dinov2.";
  } else if (!f.has("cls_token")) {
    throw std::runtime_error(
        f.path() +
        ": not a DINOv2 checkpoint: found none of 'embeddings.cls_token' (Hugging Face), "
        "'dinov2.embeddings.cls_token' or 'cls_token' (original layout)");
  }
  Reader rd{f, prefix, hf ? "Hugging Face" : "original"};
  const Shape vec{D}, sq{D, D};

  std::vector<float> pos_raw;
  if (hf) {
    patch_w_ = rd.get("embeddings.patch_embeddings.projection.weight", {D, 3, PATCH, PATCH});
    patch_b_ = rd.get("embeddings.patch_embeddings.projection.bias", vec);
    cls_ = rd.get("embeddings.cls_token", {1, 1, D});
    pos_raw = rd.get("embeddings.position_embeddings", {1, SRC * SRC + 1, D});
    norm_w_ = rd.get("layernorm.weight", vec);
    norm_b_ = rd.get("layernorm.bias", vec);
  } else {
    patch_w_ = rd.get("patch_embed.proj.weight", {D, 3, PATCH, PATCH});
    patch_b_ = rd.get("patch_embed.proj.bias", vec);
    cls_ = rd.get("cls_token", {1, 1, D});
    pos_raw = rd.get("pos_embed", {1, SRC * SRC + 1, D});
    norm_w_ = rd.get("norm.weight", vec);
    norm_b_ = rd.get("norm.bias", vec);
  }
  blocks_.resize(kDepth);
  for (int i = 0; i < kDepth; ++i) {
    Block& b = blocks_[i];
    std::string p = (hf ? "encoder.layer." : "blocks.") + std::to_string(i) + ".";
    b.norm1_w = rd.get(p + "norm1.weight", vec);
    b.norm1_b = rd.get(p + "norm1.bias", vec);
    b.norm2_w = rd.get(p + "norm2.weight", vec);
    b.norm2_b = rd.get(p + "norm2.bias", vec);
    b.fc1_w = rd.get(p + "mlp.fc1.weight", {MLP, D});
    b.fc1_b = rd.get(p + "mlp.fc1.bias", {MLP});
    b.fc2_w = rd.get(p + "mlp.fc2.weight", {D, MLP});
    b.fc2_b = rd.get(p + "mlp.fc2.bias", vec);
    if (hf) {
      // The fused projection stacks q, k, v rows, as the original `attn.qkv` does.
      for (const char* n : {"query", "key", "value"}) {
        append(b.qkv_w, rd.get(p + "attention.attention." + n + ".weight", sq));
        append(b.qkv_b, rd.get(p + "attention.attention." + n + ".bias", vec));
      }
      b.proj_w = rd.get(p + "attention.output.dense.weight", sq);
      b.proj_b = rd.get(p + "attention.output.dense.bias", vec);
      b.ls1 = rd.get(p + "layer_scale1.lambda1", vec);
      b.ls2 = rd.get(p + "layer_scale2.lambda1", vec);
    } else {
      b.qkv_w = rd.get(p + "attn.qkv.weight", {QKV, D});
      b.qkv_b = rd.get(p + "attn.qkv.bias", {QKV});
      b.proj_w = rd.get(p + "attn.proj.weight", sq);
      b.proj_b = rd.get(p + "attn.proj.bias", vec);
      b.ls1 = rd.get(p + "ls1.gamma", vec);
      b.ls2 = rd.get(p + "ls2.gamma", vec);
    }
  }

  // The identity digests the canonical fp32 weights (the raw, un-resampled position table included), not the
  // file bytes, so converting a checkpoint between layouts or dtypes without changing values keeps it.
  Fnv1a64 h;
  for (const auto* v : {&patch_w_, &patch_b_, &cls_, &pos_raw, &norm_w_, &norm_b_}) h.add_elements(*v);
  for (const Block& b : blocks_)
    for (const auto* v : {&b.norm1_w, &b.norm1_b, &b.qkv_w, &b.qkv_b, &b.proj_w, &b.proj_b, &b.ls1,
                          &b.norm2_w, &b.norm2_b, &b.fc1_w, &b.fc1_b, &b.fc2_w, &b.fc2_b, &b.ls2})
      h.add_elements(*v);
  bool orig = opts.interpolation == PosEmbedInterpolation::kOriginal;
  identity_ = std::string("dinov2_vits14(pos=") + (orig ? "original" : "huggingface") +
              ") weights-fnv1a64:" + h.hex();

  // F.interpolate maps output d to input (d + 0.5)·s − 0.5 with s = 1/scale_factor when a scale factor is
  // given (the original code's (32 + 0.1)/37), else in/out; torch forms s in double and rounds it to float.
  float scale = orig ? float(1.0 / ((GRID + 0.1) / SRC)) : float(SRC) / float(GRID);
  pos_.resize(size_t(T) * D);
  std::copy(pos_raw.begin(), pos_raw.begin() + D, pos_.begin());
  resample_positions(pos_raw.data() + D, pos_.data() + D, scale);

  cols_.assign(size_t(P) * KCOL, 0.0f);
  x_.assign(size_t(T) * D, 0.0f);
  h_.assign(size_t(T) * D, 0.0f);
  qkv_.assign(size_t(T) * QKV, 0.0f);
  // One score block per thread; describe() uses at most this many threads for attention.
  attn_slots_ = std::max(omp_get_max_threads(), omp_get_num_procs());
  scores_.assign(size_t(attn_slots_) * RB * LDS, 0.0f);
  attn_.assign(size_t(T) * D, 0.0f);
  mlp_.assign(size_t(T) * MLP, 0.0f);
}

void Dinov2Backbone::describe(const RgbView& rgb, float* out) {
  if (rgb.width != kBackboneInput || rgb.height != kBackboneInput)
    throw std::invalid_argument("Dinov2Backbone::describe: image is " + std::to_string(rgb.width) + "x" +
                                std::to_string(rgb.height) + ", expected " + std::to_string(kBackboneInput) +
                                "x" + std::to_string(kBackboneInput));
  if (!rgb.data || rgb.row_stride < 3 * kBackboneInput)
    throw std::invalid_argument("Dinov2Backbone::describe: null image or row_stride " +
                                std::to_string(rgb.row_stride) + " < " + std::to_string(3 * kBackboneInput));
  if (!out) throw std::invalid_argument("Dinov2Backbone::describe: null output");

  // ImageNet normalization after scaling to [0, 1], written as im2col rows: cols (1024, 588), column
  // c·196 + ky·14 + kx to match the conv kernel's (384, 3, 14, 14) layout.
  static const float kMean[3] = {0.485f, 0.456f, 0.406f}, kStd[3] = {0.229f, 0.224f, 0.225f};
  float lut[3][256];
  for (int c = 0; c < 3; ++c)
    for (int v = 0; v < 256; ++v) lut[c][v] = (float(v) / 255.0f - kMean[c]) / kStd[c];
  parallel_for(P, int64_t(P) * KCOL, [&](int64_t p0, int64_t p1) {
    for (int64_t p = p0; p < p1; ++p) {
      int gy = int(p / GRID), gx = int(p % GRID);
      float* col = cols_.data() + p * KCOL;
      for (int ky = 0; ky < PATCH; ++ky) {
        const uint8_t* px = rgb.data + (gy * PATCH + ky) * rgb.row_stride + gx * PATCH * 3;
        for (int kx = 0; kx < PATCH; ++kx)
          for (int c = 0; c < 3; ++c) col[c * PATCH * PATCH + ky * PATCH + kx] = lut[c][px[kx * 3 + c]];
      }
    }
  });

  // Tokens: row 0 = CLS + pos[0], row 1 + p = patch p (conv as GEMM) + bias + pos[1 + p].
  float* x = x_.data();
  linear(P, D, KCOL, cols_.data(), patch_w_.data(), x + D);
  for (int c = 0; c < D; ++c) x[c] = cls_[c] + pos_[c];
  parallel_for(P, int64_t(P) * D, [&](int64_t p0, int64_t p1) {
    for (int64_t r = p0 + 1; r < p1 + 1; ++r) {
      float* xr = x + r * D;
      const float* pr = pos_.data() + r * D;
      WM_SIMD
      for (int c = 0; c < D; ++c) xr[c] += patch_b_[c] + pr[c];
    }
  });

  float* h = h_.data();
  float* qkv = qkv_.data();
  float* attn = attn_.data();
  float* mlp = mlp_.data();
  const float qk_scale = 1.0f / std::sqrt(float(HD));  // 0.125, exact
  for (const Block& b : blocks_) {
    // Attention branch: qkv (T, 1152) = norm1(x) · Wqkvᵀ + b.
    layer_norm(x, h, T, b.norm1_w.data(), b.norm1_b.data());
    linear(T, QKV, D, h, b.qkv_w.data(), qkv);
    parallel_for(T, int64_t(T) * QKV, [&](int64_t r0, int64_t r1) {
      for (int64_t r = r0; r < r1; ++r) {
        float* row = qkv + r * QKV;
        WM_SIMD
        for (int c = 0; c < QKV; ++c) row[c] += b.qkv_b[c];
      }
    });
    // Attention in (head, row block) work items, each on one thread with its own (RB, T) score block that
    // stays in L2; the items a thread gets depend on the thread count, the arithmetic of each row does not.
    const int nt = std::min(max_threads(), attn_slots_);
#pragma omp parallel num_threads(nt) if (nt > 1)
    {
      const int t = omp_get_thread_num(), n = omp_get_num_threads();
      float* s = scores_.data() + size_t(t) * RB * LDS;
      for (int it = kItems * t / n; it < kItems * (t + 1) / n; ++it) {
        const int hd = it / NRB, r0 = (it % NRB) * RB, rows = std::min(RB, T - r0);
        const float* q = qkv + size_t(r0) * QKV + hd * HD;
        const float* k = qkv + D + hd * HD;
        const float* v = qkv + 2 * D + hd * HD;
        // s (rows, T) = scale · q (rows,64) · kᵀ (64,T)
        gemm::sgemm(rows, T, HD, qk_scale, q, QKV, 1, k, 1, QKV, 0.0f, s, LDS, 1);
        for (int r = 0; r < rows; ++r) {
          float* row = s + size_t(r) * LDS;
          float m = row[0];
#pragma omp simd reduction(max : m)
          for (int j = 0; j < T; ++j) m = row[j] > m ? row[j] : m;  // (std::max does not vectorize here)
          float sum = 0;
#pragma omp simd reduction(+ : sum)
          for (int j = 0; j < T; ++j) {
            float e = simd::exp(row[j] - m);
            row[j] = e;
            sum += e;
          }
          float inv = 1.0f / sum;
          WM_SIMD
          for (int j = 0; j < T; ++j) row[j] *= inv;
        }
        // attn[r0:r0+rows, head] (rows,64) = softmax(s) (rows,T) · v (T,64)
        gemm::sgemm(rows, HD, T, 1.0f, s, LDS, 1, v, QKV, 1, 0.0f, attn + size_t(r0) * D + hd * HD, D, 1);
      }
    }
    linear(T, D, D, attn, b.proj_w.data(), h);
    residual(x, h, b.proj_b.data(), b.ls1.data());

    // MLP branch: x += ls2 · fc2(gelu(fc1(norm2(x)))).
    layer_norm(x, h, T, b.norm2_w.data(), b.norm2_b.data());
    linear(T, MLP, D, h, b.fc1_w.data(), mlp);
    parallel_for(T, int64_t(T) * MLP * 16, [&](int64_t r0, int64_t r1) {
      for (int64_t r = r0; r < r1; ++r) {
        float* row = mlp + r * MLP;
        WM_SIMD
        for (int c = 0; c < MLP; ++c) {
          float u = row[c] + b.fc1_b[c];
          row[c] = 0.5f * u * (1.0f + simd::erf(u * 0.70710678118654752f));
        }
      }
    });
    linear(T, D, MLP, mlp, b.fc2_w.data(), h);
    residual(x, h, b.fc2_b.data(), b.ls2.data());
  }

  // Final LayerNorm of the patch tokens, then L2 normalization per patch (F.normalize, eps 1e-12).
  layer_norm(x + D, h, P, norm_w_.data(), norm_b_.data());
  parallel_for(P, int64_t(P) * D * 2, [&](int64_t p0, int64_t p1) {
    for (int64_t p = p0; p < p1; ++p) {
      const float* hr = h + p * D;
      float ss = 0;
#pragma omp simd reduction(+ : ss)
      for (int c = 0; c < D; ++c) ss += hr[c] * hr[c];
      float inv = 1.0f / std::max(std::sqrt(ss), 1e-12f);
      float* o = out + p * D;
      WM_SIMD
      for (int c = 0; c < D; ++c) o[c] = hr[c] * inv;
    }
  });
}

}  // namespace wm::nn
