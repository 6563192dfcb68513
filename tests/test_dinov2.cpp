// The DINOv2 ViT-S/14 backbone on random weights of the real architecture: against an independent PyTorch
// implementation (tests/torch_reference/dinov2_ref.py) for both position-table interpolations, the original
// key layout against the Hugging Face one, thread-count determinism, and the load / input errors.
#include <gtest/gtest.h>
#include <omp.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <filesystem>

#include "core/rng.h"
#include "core/safetensors.h"
#include "nn/backbone/dinov2.h"

using namespace wm;
using namespace wm::nn;

namespace {

constexpr int D = Dinov2Backbone::kDim, N = kBackboneInput;
constexpr size_t kGrid = size_t(kBackboneGrid) * kBackboneGrid * D;

bool torch_available() { return std::system("/usr/bin/python3 -c 'import torch' >/dev/null 2>&1") == 0; }

std::string temp_path(const std::string& name) {
  return (std::filesystem::temp_directory_path() / ("wmvs_dinov2_" + std::to_string(::getpid()) + "_" + name))
      .string();
}

// The same weights in the original facebookresearch/dinov2 key layout: q, k, v stacked into one qkv.
std::vector<NamedTensor> to_original_layout(const std::vector<NamedTensor>& hf) {
  auto find = [&](const std::string& k) -> const Tensor& {
    for (const auto& nt : hf)
      if (nt.name == k) return nt.tensor;
    throw std::runtime_error("no " + k);
  };
  std::vector<NamedTensor> o = {
      {"cls_token", find("embeddings.cls_token")},
      {"mask_token", find("embeddings.mask_token")},
      {"pos_embed", find("embeddings.position_embeddings")},
      {"patch_embed.proj.weight", find("embeddings.patch_embeddings.projection.weight")},
      {"patch_embed.proj.bias", find("embeddings.patch_embeddings.projection.bias")},
      {"norm.weight", find("layernorm.weight")},
      {"norm.bias", find("layernorm.bias")}};
  for (int i = 0; i < Dinov2Backbone::kDepth; ++i) {
    std::string h = "encoder.layer." + std::to_string(i) + ".", b = "blocks." + std::to_string(i) + ".";
    for (const char* n : {"norm1.weight", "norm1.bias", "norm2.weight", "norm2.bias", "mlp.fc1.weight",
                          "mlp.fc1.bias", "mlp.fc2.weight", "mlp.fc2.bias"})
      o.push_back({b + n, find(h + n)});
    for (const char* part : {"weight", "bias"}) {
      std::vector<float> qkv;
      for (const char* n : {"query", "key", "value"}) {
        std::vector<float> v = find(h + "attention.attention." + n + "." + part).to_floats();
        qkv.insert(qkv.end(), v.begin(), v.end());
      }
      Shape s = std::string(part) == "weight" ? Shape{3 * D, D} : Shape{3 * D};
      o.push_back({b + "attn.qkv." + part, Tensor::from_floats(qkv, s)});
    }
    o.push_back({b + "attn.proj.weight", find(h + "attention.output.dense.weight")});
    o.push_back({b + "attn.proj.bias", find(h + "attention.output.dense.bias")});
    o.push_back({b + "ls1.gamma", find(h + "layer_scale1.lambda1")});
    o.push_back({b + "ls2.gamma", find(h + "layer_scale2.lambda1")});
  }
  return o;
}

SafetensorsFile in_memory(const std::vector<NamedTensor>& t, const std::string& path = "mem.safetensors") {
  SafetensorsFile f;
  f.path = path;
  f.tensors = t;
  f.stored_dtypes.assign(t.size(), "F32");
  return f;
}

// Random weights and image shared by all tests of a process (ctest runs each test in its own), with the
// weight files written only when a test asks for them and removed at exit.
struct Shared {
  std::vector<NamedTensor> weights = random_dinov2_weights(7);
  std::vector<uint8_t> image = std::vector<uint8_t>(size_t(N) * N * 3);
  Shared() {
    Rng rng(11);
    // A smooth gradient plus noise, so neighbouring patches are related but not equal.
    for (int y = 0; y < N; ++y)
      for (int x = 0; x < N; ++x)
        for (int c = 0; c < 3; ++c) {
          double v = 128 + 90 * std::sin(0.013 * (x + 2 * c * y) + 0.007 * y) + 30 * rng.normal();
          image[(size_t(y) * N + x) * 3 + c] = uint8_t(std::clamp(v, 0.0, 255.0));
        }
  }
  ~Shared() {
    if (!hf_path_.empty()) std::filesystem::remove(hf_path_);
    if (!orig_path_.empty()) std::filesystem::remove(orig_path_);
  }
  RgbView view() const { return {image.data(), N, N, 3 * N}; }
  // The weights as a Hugging Face layout file / an original layout file.
  const std::string& hf_path() {
    if (hf_path_.empty()) save_safetensors(hf_path_ = temp_path("hf.safetensors"), weights);
    return hf_path_;
  }
  const std::string& orig_path() {
    if (orig_path_.empty())
      save_safetensors(orig_path_ = temp_path("orig.safetensors"), to_original_layout(weights));
    return orig_path_;
  }

 private:
  std::string hf_path_, orig_path_;
};

Shared& setup() {
  static Shared s;
  return s;
}

std::vector<float> describe(Dinov2Backbone& b, const RgbView& v) {
  std::vector<float> out(kGrid);
  b.describe(v, out.data());
  return out;
}

double max_abs(const float* a, size_t n) {
  double m = 0;
  for (size_t i = 0; i < n; ++i) m = std::max(m, double(std::abs(a[i])));
  return m;
}

// ‖ours − ref‖∞ / ‖ref‖∞ ≤ rel, and every element within atol + rtol·|ref|.
void expect_close(const float* ours, const float* ref, size_t n, double rel, double atol, double rtol,
                  const std::string& what) {
  double worst = 0, scale = max_abs(ref, n);
  size_t bad = 0, first_bad = 0;
  for (size_t i = 0; i < n; ++i) {
    double d = std::abs(double(ours[i]) - ref[i]);
    worst = std::max(worst, d);
    if (d > atol + rtol * std::abs(ref[i]) && bad++ == 0) first_bad = i;
  }
  std::printf("  %s: max |diff| %.3g, ‖ref‖∞ %.3g, relative %.3g\n", what.c_str(), worst, scale,
              worst / scale);
  EXPECT_LE(worst / scale, rel) << what;
  EXPECT_EQ(bad, 0u) << what << ": first at " << first_bad << ": " << ours[first_bad] << " vs "
                     << ref[first_bad];
}

}  // namespace

TEST(Dinov2, MatchesTorchInBothInterpolationModes) {
  if (!torch_available()) GTEST_SKIP() << "python3-torch is not installed (scripts/test.sh installs it)";
  Shared& s = setup();
  std::string img_path = temp_path("image.safetensors"), out_path = temp_path("ref.safetensors");
  std::vector<float> img(s.image.begin(), s.image.end());
  save_safetensors(img_path, {{"image", Tensor::from_floats(img, {N, N, 3})}});
  std::string cmd = std::string("cd ") + WMVS_SOURCE_DIR +
                    "/tests/torch_reference && /usr/bin/python3 dinov2_ref.py " + s.hf_path() + " " +
                    img_path + " " + out_path;
  ASSERT_EQ(std::system(cmd.c_str()), 0) << cmd;
  SafetensorsFile ref = load_safetensors(out_path);
  std::filesystem::remove(img_path);
  std::filesystem::remove(out_path);

  std::vector<float> grids[2];
  const char* names[2] = {"original", "hf"};
  for (int m = 0; m < 2; ++m) {
    Dinov2Options opts{m == 0 ? PosEmbedInterpolation::kOriginal : PosEmbedInterpolation::kHuggingFace};
    Dinov2Backbone b(s.hf_path(), opts);
    std::vector<float> pos_ref = ref.get(std::string("pos_") + names[m]).to_floats();
    ASSERT_EQ(pos_ref.size(), size_t(Dinov2Backbone::kTokens) * D);
    // torch's fp32 kernel loses a few ulp in its cubic weights (its own fp32 and fp64 results differ by
    // ~2e-6 relative); ours computes in double from the same fp32-rounded scale.
    expect_close(b.position_table(), pos_ref.data(), pos_ref.size(), 5e-6, 1e-5, 0,
                 std::string("pos vs torch fp32, ") + names[m]);
    if (m == 1) {
      // With size=(32,32) the scale 37/32 is exact in both precisions, so fp64 torch is the exact answer.
      std::vector<float> pos64 = ref.get("pos64_hf").to_floats();
      expect_close(b.position_table(), pos64.data(), pos64.size(), 2e-7, 1e-6, 0, "pos vs torch fp64, hf");
    }
    grids[m] = describe(b, s.view());
    std::vector<float> g_ref = ref.get(std::string("grid_") + names[m]).to_floats();
    ASSERT_EQ(g_ref.size(), kGrid);
    expect_close(grids[m].data(), g_ref.data(), kGrid, 1e-4, 2e-5, 1e-3, std::string("grid ") + names[m]);
  }
  // The option matters: the two tables, and so the descriptors, differ well beyond the tolerance.
  double diff = 0;
  for (size_t i = 0; i < kGrid; ++i) diff = std::max(diff, double(std::abs(grids[0][i] - grids[1][i])));
  EXPECT_GT(diff, 1e-2) << "original and Hugging Face interpolation give the same descriptors";
}

TEST(Dinov2, OriginalLayoutAndPrefixGiveTheSameModel) {
  Shared& s = setup();
  Dinov2Backbone hf(s.hf_path()), orig(s.orig_path());
  EXPECT_EQ(hf.identity(), orig.identity());
  EXPECT_EQ(hf.identity().rfind("dinov2_vits14(pos=original) weights-fnv1a64:", 0), 0u) << hf.identity();
  EXPECT_EQ(hf.dim(), 384);
  std::vector<float> a = describe(hf, s.view()), b = describe(orig, s.view());
  EXPECT_TRUE(a == b) << "original-layout weights give different descriptors";
  // Descriptors are unit vectors.
  for (int p : {0, 517, 1023}) {
    double n2 = 0;
    for (int c = 0; c < D; ++c) n2 += double(a[p * D + c]) * a[p * D + c];
    EXPECT_NEAR(n2, 1.0, 1e-5) << "patch " << p;
  }

  // Hugging Face files saved from Dinov2Model's parent carry a "dinov2." prefix.
  std::vector<NamedTensor> prefixed = s.weights;
  for (auto& nt : prefixed) nt.name = "dinov2." + nt.name;
  prefixed.push_back({"classifier.weight", Tensor::zeros({1000, 2 * D})});  // a head: ignored
  EXPECT_EQ(Dinov2Backbone(in_memory(prefixed)).identity(), hf.identity());

  // The identity follows the weights and the option.
  std::vector<NamedTensor> changed = s.weights;
  changed[10].tensor = changed[10].tensor.clone();
  changed[10].tensor.data<float>()[3] += 1e-3f;
  EXPECT_NE(Dinov2Backbone(in_memory(changed)).identity(), hf.identity());
  Dinov2Backbone hfmode(in_memory(s.weights), {PosEmbedInterpolation::kHuggingFace});
  EXPECT_EQ(hfmode.identity().rfind("dinov2_vits14(pos=huggingface) weights-fnv1a64:", 0), 0u)
      << hfmode.identity();
}

TEST(Dinov2, DeterministicAcrossThreadsAndRowStride) {
  const Shared& s = setup();
  Dinov2Backbone b(in_memory(s.weights));
  std::vector<float> two = describe(b, s.view());
  // Same image with padded rows.
  const int64_t stride = 3 * N + 13;
  std::vector<uint8_t> padded(size_t(stride) * N, 0xAB);
  for (int y = 0; y < N; ++y)
    std::copy_n(s.image.data() + size_t(y) * 3 * N, 3 * N, padded.data() + y * stride);
  int saved = omp_get_max_threads();
  omp_set_num_threads(1);
  std::vector<float> one = describe(b, {padded.data(), N, N, stride});
  omp_set_num_threads(saved);
  EXPECT_TRUE(one == two) << "result depends on the thread count or the row stride";
  // A second call on the same instance (scratch reused) gives the same result.
  EXPECT_TRUE(describe(b, s.view()) == two);
}

TEST(Dinov2, LoadErrorsNameFileKeyAndShape) {
  const Shared& s = setup();
  {
    std::vector<NamedTensor> w;
    for (const auto& nt : s.weights)
      if (nt.name != "encoder.layer.7.mlp.fc2.bias") w.push_back(nt);
    try {
      Dinov2Backbone b(in_memory(w, "/some/dir/missing.safetensors"));
      FAIL() << "missing key accepted";
    } catch (const std::runtime_error& e) {
      std::string m = e.what();
      EXPECT_NE(m.find("/some/dir/missing.safetensors"), std::string::npos) << m;
      EXPECT_NE(m.find("'encoder.layer.7.mlp.fc2.bias'"), std::string::npos) << m;
    }
  }
  {
    std::vector<NamedTensor> w = s.weights;
    for (auto& nt : w)
      if (nt.name == "encoder.layer.3.attention.attention.key.weight") nt.tensor = Tensor::zeros({D, D - 1});
    try {
      Dinov2Backbone b(in_memory(w, "shape.safetensors"));
      FAIL() << "wrong shape accepted";
    } catch (const std::runtime_error& e) {
      std::string m = e.what();
      EXPECT_NE(m.find("shape.safetensors"), std::string::npos) << m;
      EXPECT_NE(m.find("'encoder.layer.3.attention.attention.key.weight'"), std::string::npos) << m;
      EXPECT_NE(m.find("(384,383)"), std::string::npos) << m;
      EXPECT_NE(m.find("(384,384)"), std::string::npos) << m;
    }
  }
  {
    // Original layout: wrong qkv shape.
    std::vector<NamedTensor> w = to_original_layout(s.weights);
    for (auto& nt : w)
      if (nt.name == "blocks.0.attn.qkv.weight") nt.tensor = Tensor::zeros({D, D});
    try {
      Dinov2Backbone b(in_memory(w, "orig.safetensors"));
      FAIL() << "wrong shape accepted";
    } catch (const std::runtime_error& e) {
      std::string m = e.what();
      EXPECT_NE(m.find("'blocks.0.attn.qkv.weight'"), std::string::npos) << m;
      EXPECT_NE(m.find("(1152,384)"), std::string::npos) << m;
    }
  }
  EXPECT_THROW(Dinov2Backbone(in_memory({{"head.weight", Tensor::zeros({3})}})), std::runtime_error);
  EXPECT_THROW(Dinov2Backbone(temp_path("does_not_exist.safetensors")), std::runtime_error);
}

TEST(Dinov2, WrongImageSizeIsInvalidArgument) {
  const Shared& s = setup();
  Dinov2Backbone b(in_memory(s.weights));
  std::vector<float> out(kGrid);
  try {
    b.describe({s.image.data(), N - 1, N, 3 * N}, out.data());
    FAIL() << "447 wide image accepted";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("447x448"), std::string::npos) << e.what();
  }
  EXPECT_THROW(b.describe({s.image.data(), N, N + 1, 3 * N}, out.data()), std::invalid_argument);
  EXPECT_THROW(b.describe({nullptr, N, N, 3 * N}, out.data()), std::invalid_argument);
}
