// The exported model file and the runtime's frozen model: the runtime computes what the training modules
// compute for the same weights, and refuses a file whose format, version, checksum or shapes do not fit.
#include <gtest/gtest.h>

#include <cstring>
#include <filesystem>
#include <fstream>
#include <functional>

#include "core/autograd.h"
#include "core/ops/conv.h"
#include "core/ops/elementwise.h"
#include "core/safetensors.h"
#include "deploy/runtime/frozen_model.h"
#include "nn/inference/kernels.h"
#include "train/export.h"

namespace fs = std::filesystem;
using namespace wm;

namespace {

fs::path dir() {
  static const fs::path d = [] {
    fs::path p = fs::temp_directory_path() / "wmvs_test_runtime_model";
    fs::create_directories(p);
    return p;
  }();
  return d;
}

// Paper-shaped adapter input (33 × 32²) at small widths, so the real code path runs quickly.
nn::WorldModelConfig small_model() {
  nn::WorldModelConfig c;
  c.latent = 16, c.layers = 2, c.heads = 2, c.ff = 24, c.history = 4;
  c.adapter_widths = {8, 16, 16};
  c.pool = 8, c.groups = 4, c.dynamics_hidden = 20, c.error_hidden = 12;
  c.normalize_proprio = true;
  return c;
}

nn::PolicyConfig small_policy() {
  nn::PolicyConfig p;
  p.latent = 16, p.layers = 2, p.heads = 4, p.ff = 20, p.history = 4;
  p.normalize_proprio = true;
  return p;
}

// Norm weights away from 1/0 and non-identity input statistics, so a runtime that skipped either would fail.
void perturb(nn::Module& m, Rng& rng) {
  NoGradGuard ng;
  for (auto& nt : m.state_dict()) {
    const std::string& n = nt.name;
    if (n.find("norm") != std::string::npos || n.find("gn") != std::string::npos ||
        n.find("proprio") != std::string::npos)
      nt.tensor.copy_(add(mul(Tensor::randn(nt.tensor.shape(), rng), 0.3),
                          n.find("mean") != std::string::npos ? 0.2 : 1.0));
  }
}

deploy::ChannelMap random_map(int dim, Rng& rng) {
  deploy::ChannelMap m;
  m.dim = dim;
  for (int i = 0; i < dim; ++i) m.mean.push_back(float(rng.normal()));
  for (int i = 0; i < deploy::kAdapterChannels * dim; ++i) m.components.push_back(float(rng.normal()));
  for (int i = 0; i < deploy::kAdapterChannels; ++i) m.variance.push_back(1.0 + i);
  return m;
}

struct Fixture {
  nn::WorldModel wm{small_model(), uint64_t(3)};
  nn::Policy policy{small_policy(), uint64_t(4)};
  deploy::ModelInfo info;
  deploy::ChannelMap map;
  std::string path = (dir() / "model.wmvs").string();
  Fixture() {
    Rng rng(11);
    perturb(wm, rng);
    perturb(policy, rng);
    wm.eval(), policy.eval();
    map = random_map(40, rng);
    info.world_model = small_model();
    info.policy = small_policy();
    info.sigma = {0.2, 0.15, 0.1, 0.3};
    info.backbone = "test_backbone";
    info.perception = {{"backbone", {{"type", "oriented_gradients"}}}, {"tracker", nlohmann::json::object()}};
    train::write_model_file(path, wm, policy, map, info);
  }
};

std::vector<float> floats(const Tensor& t) {
  std::vector<double> v = t.contiguous().to_vector();
  return std::vector<float>(v.begin(), v.end());
}

void expect_close(const std::vector<float>& got, const Tensor& want, const char* what) {
  const std::vector<double> w = want.contiguous().to_vector();
  ASSERT_EQ(got.size(), w.size()) << what;
  double scale = 1e-6;
  for (double x : w) scale = std::max(scale, std::abs(x));
  for (size_t i = 0; i < w.size(); ++i) EXPECT_NEAR(got[i], w[i], 2e-5 * scale) << what << " [" << i << "]";
}

std::string error_of(const std::string& path) {
  try {
    deploy::FrozenModel m(path);
  } catch (const std::exception& e) {
    return e.what();
  }
  return "";
}

// Rewrites `src` as `dst` after `edit` changes its metadata; the checksum is recomputed when `rechecksum`.
void rewrite(const std::string& src, const std::string& dst,
             const std::function<void(std::map<std::string, std::string>&)>& edit, bool rechecksum,
             const std::function<void(std::vector<NamedTensor>&)>& edit_tensors = {}) {
  SafetensorsFile f = load_safetensors(src);
  edit(f.metadata);
  if (edit_tensors) edit_tensors(f.tensors);
  if (rechecksum) {
    deploy::ModelChecksum sum;
    for (const NamedTensor& t : f.tensors) {
      const Tensor c = t.tensor.contiguous();
      sum.tensor(t.name, c.dtype() == DType::F32 ? "F32" : "F64",
                 std::vector<int64_t>(c.shape().begin(), c.shape().end()), c.raw_data(),
                 uint64_t(c.numel()) * dtype_size(c.dtype()));
    }
    sum.metadata(f.metadata);
    f.metadata["checksum"] = sum.hex();
  }
  save_safetensors(dst, f.tensors, f.metadata);
}

}  // namespace

TEST(RuntimeModel, EveryPartEqualsTheTrainingModules) {
  Fixture fx;
  deploy::FrozenModel model(fx.path);
  deploy::InferenceWorkspace ws(model);
  const nn::WorldModelConfig& c = fx.info.world_model;
  const int64_t D = c.latent, L = c.tokens();
  Rng rng(21);
  NoGradGuard ng;

  // Adapter on one input.
  const Tensor x = Tensor::randn({1, c.in_channels, c.image_size, c.image_size}, rng);
  std::vector<float> v(static_cast<size_t>(D));
  model.adapt(floats(x).data(), v.data(), ws);
  expect_close(v, fx.wm.adapter->forward(x), "adapter");

  // Encoder at every window length (the last layer computes only the last row).
  for (int64_t len = 1; len <= L; ++len) {
    const Tensor vs = Tensor::randn({1, len, D}, rng), q = Tensor::randn({1, len, c.q_dim}, rng),
                 a = mul(Tensor::randn({1, len, c.action_dim}, rng), 0.1),
                 dt = add(mul(Tensor::randn({1, len, 1}, rng), 0.01), 0.2);
    std::vector<float> z(static_cast<size_t>(D));
    model.encode(floats(vs).data(), floats(q).data(), floats(a).data(), floats(dt).data(), len, z.data(), ws);
    expect_close(z, fx.wm.encoder->forward(vs, q, a, dt), "encoder");
  }
  // Goal latent, error head, dynamics, policy.
  const Tensor vg = Tensor::randn({1, D}, rng), z = Tensor::randn({1, D}, rng);
  std::vector<float> zg(static_cast<size_t>(D)), e(static_cast<size_t>(c.error_dim)),
      zn(static_cast<size_t>(D)), act(static_cast<size_t>(c.action_dim));
  model.encode_goal(floats(vg).data(), zg.data(), ws);
  const Tensor zg_ref = fx.wm.encoder->encode_goal(vg);
  expect_close(zg, zg_ref, "goal latent");
  model.predict_error(floats(z).data(), floats(zg_ref).data(), e.data(), ws);
  expect_close(e, fx.wm.err->forward(z, zg_ref), "error head");
  const Tensor q = Tensor::randn({1, c.q_dim}, rng), dq = mul(Tensor::randn({1, c.action_dim}, rng), 0.02);
  model.predict_next(floats(z).data(), floats(q).data(), floats(dq).data(), 0.2f, zn.data(), ws);
  expect_close(zn, fx.wm.dyn->forward(z, q, dq, Tensor::full({1, 1}, 0.2)), "dynamics");
  const Tensor qh = Tensor::randn({1, fx.info.policy.history_tokens(), c.q_dim}, rng);
  model.act(floats(z).data(), floats(zg_ref).data(), floats(qh).data(), act.data(), ws);
  expect_close(act, fx.policy.forward(z, zg_ref, qh), "policy");

  // The metadata and the channel map come back as written.
  EXPECT_EQ(model.info().backbone, "test_backbone");
  EXPECT_EQ(model.info().sigma, fx.info.sigma);
  EXPECT_EQ(model.channel_map().components, fx.map.components);
  EXPECT_EQ(model.channel_map().variance, fx.map.variance);
  EXPECT_EQ(model.info().world_model.adapter_widths, c.adapter_widths);
}

// The adapter's mask-moment branch (off in the fixture's model) on a mask-like last channel.
TEST(RuntimeModel, AdapterWithMaskMomentsEqualsTheTrainingModule) {
  nn::WorldModelConfig c = small_model();
  c.mask_moments = true;
  nn::WorldModel wm(c, uint64_t(5));
  nn::Policy policy(small_policy(), uint64_t(6));
  Rng rng(12);
  perturb(wm, rng);
  wm.eval(), policy.eval();
  deploy::ModelInfo info;
  info.world_model = c;
  info.policy = small_policy();
  info.sigma = {0.2, 0.15, 0.1, 0.3};
  info.backbone = "test_backbone";
  info.perception = {{"backbone", {{"type", "oriented_gradients"}}}, {"tracker", nlohmann::json::object()}};
  const std::string path = (dir() / "moments.wmvs").string();
  train::write_model_file(path, wm, policy, random_map(40, rng), info);
  deploy::FrozenModel model(path);
  ASSERT_TRUE(model.info().world_model.mask_moments);
  deploy::InferenceWorkspace ws(model);
  NoGradGuard ng;
  Tensor x = Tensor::randn({1, c.in_channels, c.image_size, c.image_size}, rng);
  x.narrow(1, c.in_channels - 1, 1).copy_(Tensor::uniform({1, 1, c.image_size, c.image_size}, rng, 0, 1));
  std::vector<float> v(static_cast<size_t>(c.latent));
  model.adapt(floats(x).data(), v.data(), ws);
  const Tensor want = wm.adapter->forward(x);
  expect_close(v, want, "adapter with mask moments");
  // The branch matters, so the comparison above would see a runtime without it: zeroing its weights moves
  // the output.
  wm.adapter->moments->weight.copy_(Tensor::zeros(wm.adapter->moments->weight.shape()));
  const std::vector<double> a = want.to_vector(), b = wm.adapter->forward(x).to_vector();
  double diff = 0;
  for (size_t i = 0; i < a.size(); ++i) diff = std::max(diff, std::abs(a[i] - b[i]));
  EXPECT_GT(diff, 1e-3);
}

TEST(RuntimeModel, RefusesCorruptTruncatedForeignAndMismatchedFilesSayingWhy) {
  Fixture fx;
  const std::string bad = (dir() / "bad.wmvs").string();
  // A flipped byte in the weights: checksum.
  {
    std::string bytes;
    {
      std::ifstream in(fx.path, std::ios::binary);
      bytes.assign(std::istreambuf_iterator<char>(in), {});
    }
    bytes[bytes.size() - 100] ^= 0x10;
    std::ofstream(bad, std::ios::binary) << bytes;
    EXPECT_NE(error_of(bad).find("checksum mismatch"), std::string::npos) << error_of(bad);
    // Truncated: the container's own check names the tensor past the end.
    bytes.resize(bytes.size() / 2);
    std::ofstream(bad, std::ios::binary | std::ios::trunc) << bytes;
    EXPECT_NE(error_of(bad).find("truncated"), std::string::npos) << error_of(bad);
    EXPECT_EQ(error_of(bad).rfind(bad, 0), 0u) << "the error starts with the path";
  }
  // Another version, another format (a training checkpoint), a missing file.
  rewrite(
      fx.path, bad, [](auto& md) { md["version"] = "2"; }, true);
  EXPECT_NE(error_of(bad).find("version 2"), std::string::npos) << error_of(bad);
  rewrite(
      fx.path, bad, [](auto& md) { md["format"] = "wmvs-checkpoint"; }, true);
  EXPECT_NE(error_of(bad).find("wmvs export"), std::string::npos) << error_of(bad);
  EXPECT_NE(error_of((dir() / "none.wmvs").string()).find("cannot open"), std::string::npos);
  // Metadata edited without a new checksum.
  rewrite(
      fx.path, bad, [](auto& md) { md["sigma"] = "[1,1,1,1]"; }, false);
  EXPECT_NE(error_of(bad).find("checksum mismatch"), std::string::npos) << error_of(bad);
  // Shapes that do not fit the config: named tensor and both shapes; a missing tensor; an extra one.
  rewrite(
      fx.path, bad,
      [](auto& md) {
        nlohmann::json m = nlohmann::json::parse(md["world_model"]);
        m["ff"] = 28;
        md["world_model"] = m.dump();
      },
      true);
  const std::string shapes = error_of(bad);
  EXPECT_NE(shapes.find("'world_model.encoder.layers.0.ff1.weight' has shape (24,16), expected (28,16)"),
            std::string::npos)
      << shapes;
  rewrite(
      fx.path, bad, [](auto&) {}, true,
      [](std::vector<NamedTensor>& t) {
        t.erase(std::remove_if(t.begin(), t.end(),
                               [](const NamedTensor& n) { return n.name == "policy.head.bias"; }),
                t.end());
        t.push_back({"policy.extra", Tensor::zeros({2})});
      });
  const std::string names = error_of(bad);
  EXPECT_NE(names.find("missing tensors: 'policy.head.bias'"), std::string::npos) << names;
  EXPECT_NE(names.find("unexpected tensors: 'policy.extra'"), std::string::npos) << names;
  // The export writes atomically: a failed write leaves the old file whole.
  const std::string before = [&] {
    std::ifstream in(fx.path, std::ios::binary);
    return std::string(std::istreambuf_iterator<char>(in), {});
  }();
  deploy::ChannelMap empty;
  EXPECT_THROW(train::write_model_file(fx.path, fx.wm, fx.policy, empty, fx.info), std::invalid_argument);
  std::ifstream in(fx.path, std::ios::binary);
  EXPECT_EQ(std::string(std::istreambuf_iterator<char>(in), {}), before);
}

// PyTorch reads the exported file (its own reader, no help from this project) into the reference model of
// ../shared/anchors and computes the same deployment step as the runtime.
TEST(RuntimeModel, PyTorchReadsTheFileAndComputesTheSameDeployStep) {
  const std::string ref = std::string(WMVS_SOURCE_DIR) + "/../shared/anchors/torch_wmvs.py";
  if (!fs::exists(ref))
    GTEST_SKIP() << "reference model " << ref << " is missing (it lives outside the repository)";
  if (std::system("/usr/bin/python3 -c 'import torch' >/dev/null 2>&1") != 0)
    GTEST_SKIP() << "python3-torch is not installed for /usr/bin/python3";
  // Paper sizes (the reference classes are hard-wired to them), no input normalization (the reference has
  // none).
  nn::WorldModel wm(nn::WorldModelConfig{}, uint64_t(7));
  nn::Policy policy(nn::PolicyConfig{}, uint64_t(8));
  Rng rng(9);
  {
    NoGradGuard ng;
    for (nn::Module* m : {static_cast<nn::Module*>(&wm), static_cast<nn::Module*>(&policy)})
      for (auto& nt : m->named_parameters())
        if (nt.name.find("norm") != std::string::npos || nt.name.find("gn") != std::string::npos)
          nt.tensor.copy_(add(mul(Tensor::randn(nt.tensor.shape(), rng), 0.3), 1.0));
  }
  deploy::ModelInfo info;
  info.sigma = {1, 1, 1, 1};
  info.backbone = "test";
  info.perception = {{"backbone", nlohmann::json::object()}};
  const std::string path = (dir() / "paper.wmvs").string();
  train::write_model_file(path, wm, policy, random_map(130, rng), info);

  deploy::FrozenModel model(path);
  deploy::InferenceWorkspace ws(model);
  const int64_t L = 11, D = 256, n = model.input_floats();
  const Tensor frames = Tensor::randn({L + 1, 33, 32, 32}, rng), q = Tensor::randn({1, L, 7}, rng),
               a = mul(Tensor::randn({1, L, 7}, rng), 0.05),
               dt = add(mul(Tensor::randn({1, L, 1}, rng), 0.01), 0.2);
  const std::vector<float> f = floats(frames);
  std::vector<float> v(static_cast<size_t>(L * D)), vg(static_cast<size_t>(D)), z(vg.size()), zg(vg.size()),
      e(4), act(7);
  for (int64_t t = 0; t < L; ++t) model.adapt(f.data() + t * n, v.data() + t * D, ws);
  model.adapt(f.data() + L * n, vg.data(), ws);
  model.encode(v.data(), floats(q).data(), floats(a).data(), floats(dt).data(), L, z.data(), ws);
  model.encode_goal(vg.data(), zg.data(), ws);
  model.predict_error(z.data(), zg.data(), e.data(), ws);
  model.act(z.data(), zg.data(), floats(q).data(), act.data(), ws);

  const std::string in = (dir() / "deploy_in.safetensors").string(),
                    out = (dir() / "deploy_out.safetensors").string();
  save_safetensors(in, {{"frames", frames}, {"q", q}, {"a_prev", a}, {"dt", dt}});
  const std::string cmd = std::string("cd ") + WMVS_SOURCE_DIR +
                          "/tests/torch_reference && /usr/bin/python3 deploy_ref.py " + ref + " " + path +
                          " " + in + " " + out;
  ASSERT_EQ(std::system(cmd.c_str()), 0) << cmd;
  const SafetensorsFile r = load_safetensors(out);
  expect_close(z, r.get("z"), "z");
  expect_close(zg, r.get("z_g"), "z_g");
  expect_close(e, r.get("e"), "e");
  expect_close(act, r.get("action"), "action");
}

// The runtime's depthwise kernel walks each tap over the column range it reaches inside the image; on
// every size, stride and channel count it must give the training op's convolution (padding 1, one group per
// channel), including images smaller than the kernel.
TEST(InferenceKernels, DepthwiseConvEqualsTheTrainingConvolutionOnEverySizeAndStride) {
  Rng rng(11);
  for (int64_t S : {1, 2, 3, 5, 8, 31, 32})
    for (int stride : {1, 2})
      for (int64_t C : {1, 3}) {
        const Tensor x = Tensor::randn({1, C, S, S}, rng), w = Tensor::randn({C, 1, 3, 3}, rng),
                     b = Tensor::randn({C}, rng);
        NoGradGuard no_grad;
        const std::vector<float> want = conv2d(x, w, b, stride, 1, int(C)).contiguous().to_floats();
        const int64_t So = (S - 1) / stride + 1;
        std::vector<float> got(size_t(C * So * So), NAN);
        const std::vector<float> xs = x.to_floats(), ws = w.to_floats(), bs = b.to_floats();
        nn::inference::depthwise_conv3x3(xs.data(), C, S, stride, ws.data(), bs.data(), got.data());
        ASSERT_EQ(got.size(), want.size()) << "S " << S << " stride " << stride;
        for (size_t i = 0; i < got.size(); ++i)
          ASSERT_NEAR(got[i], want[i], 1e-5 * (1 + std::abs(want[i])))
              << "S " << S << " stride " << stride << " C " << C << " [" << i << "]";
      }
}
