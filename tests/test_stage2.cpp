// Stage 2: the policy module (gradients, paper-size layout, the PyTorch reference), the loss through the
// frozen world model (its gradient in float64, K / ρ / ε as configured, masks), the frozen world model
// staying frozen, determinism, exact resume after a kill, evaluation and refusals, on the tiny preset.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <set>

#include "cli_util.h"
#include "core/autograd.h"
#include "core/ops/elementwise.h"
#include "core/ops/reduce.h"
#include "core/ops/shape_ops.h"
#include "core/optim.h"
#include "core/safetensors.h"
#include "gradcheck.h"
#include "nn/policy.h"
#include "stage_fixture.h"
#include "train/proprio_stats.h"
#include "train/stage1.h"
#include "train/stage2.h"
#include "train/stage2_eval.h"
#include "train/stage2_latent_cache.h"
#include "train/stage2_loss.h"

using namespace wm;
using namespace wm::train;
namespace fs = std::filesystem;
using wm::testing::expect_same_tensors;
using wm::testing::gradcheck;
using wm::testing::leaf;

namespace {

const std::string kRef = std::string(WMVS_SOURCE_DIR) + "/../shared/anchors/torch_wmvs.py";

fs::path dir() {
  static const fs::path d = wm::testing::scratch_dir("wmvs_test_stage2");
  return d;
}

std::string fresh(const std::string& name) {
  fs::remove_all(dir() / name);
  return (dir() / name).string();
}

std::string cli(const std::string& args, int* code, const std::string& env = "") {
  return wm::testing::run_cli(args, code, (dir() / "cli_output.txt").string(), env);
}

const std::string& features_path() {
  static const std::string p = wm::testing::tiny_feature_file(dir());
  return p;
}

const nlohmann::json kTinyModel = {{"latent", 16}, {"layers", 1},           {"heads", 2},
                                   {"ff", 32},     {"history", 10},         {"adapter_widths", {8, 16}},
                                   {"groups", 4},  {"dynamics_hidden", 32}, {"error_hidden", 16}};

// A tiny Stage 1 config whose run lives in <dir>/<out>.
std::string write_stage1_config(const std::string& name, const std::string& out, uint64_t seed = 5,
                                const std::function<void(nlohmann::json&)>& patch = {}) {
  nlohmann::json c = {{"stage", 1},
                      {"out", (dir() / out).string()},
                      {"data", {{"features", features_path()}, {"backbone", "oriented_gradients"}}},
                      {"model", kTinyModel},
                      {"optim", {{"lr", 3e-3}, {"warmup_steps", 2}, {"min_lr", 1e-5}}},
                      {"train", {{"batch", 16}, {"windows_per_run", 4}, {"max_epochs", 2}, {"seed", seed}}}};
  if (patch) patch(c);
  const std::string path = (dir() / (name + ".json")).string();
  std::ofstream(path) << c.dump(2);
  return path;
}

// The tiny world model the Stage 2 tests train against: trained once per executable build.
const std::string& stage1_config() {
  static const std::string path = [] {
    const std::string p = write_stage1_config("stage1", "wm");
    const fs::path stamp = dir() / "wm" / "complete";
    if (!wm::testing::fresh_stamp(stamp)) {
      fs::remove_all(dir() / "wm");
      int code = 0;
      const std::string log = cli("train --config " + p, &code);
      EXPECT_EQ(code, 0) << log;
      std::ofstream(stamp) << "ok\n";
    }
    return p;
  }();
  return path;
}

// A tiny Stage 2 config on that world model; `patch` edits it before it is written.
std::string write_config(const std::string& name, const std::function<void(nlohmann::json&)>& patch = {}) {
  nlohmann::json c = {{"stage", 2},
                      {"out", (dir() / ("run_" + name)).string()},
                      {"world_model", {{"config", fs::path(stage1_config()).filename().string()}}},
                      {"data", {{"features", features_path()}, {"backbone", "oriented_gradients"}}},
                      {"policy", {{"latent", 16}, {"layers", 1}, {"heads", 2}, {"ff", 32}, {"history", 10}}},
                      {"loss", {{"K", 3}, {"rho", 0.9}, {"epsilon", 0.02}}},
                      {"optim", {{"lr", 3e-3}, {"warmup_steps", 2}, {"min_lr", 1e-5}}},
                      {"train",
                       {{"batch", 16},
                        {"windows_per_run", 4},
                        {"max_epochs", 3},
                        {"patience", 5},
                        {"checkpoint_every_steps", 3},
                        {"seed", 5}}}};
  if (patch) patch(c);
  const std::string path = (dir() / (name + ".json")).string();
  std::ofstream(path) << c.dump(2);
  return path;
}

const TrajectorySet& train_set() {
  static const TrajectorySet s = [] {
    auto r = data::FeatureDatasetReader::open(features_path());
    return TrajectorySet::load(*r, r->info().split.train, ActionSource::kFiniteDifference);
  }();
  return s;
}

nn::WorldModelConfig tiny_model() {
  ConfigReader r(kTinyModel, "test");
  return read_world_model_config(r);
}

nn::PolicyConfig tiny_policy() {
  nn::PolicyConfig p;
  p.latent = 16, p.layers = 1, p.heads = 2, p.ff = 32, p.history = 10;
  return p;
}

std::vector<Tensor> with(std::vector<Tensor> a, std::initializer_list<Tensor> b) {
  a.insert(a.end(), b.begin(), b.end());
  return a;
}

// Norm layers start at weight 1, bias 0; random values make a swapped or ignored affine term visible.
void randomize_norms(nn::Module& m, Rng& rng) {
  NoGradGuard ng;
  for (auto& nt : m.named_parameters())
    if (nt.name.find("norm") != std::string::npos || nt.name.find("gn") != std::string::npos)
      nt.tensor.copy_(add(mul(Tensor::randn(nt.tensor.shape(), rng, nt.tensor.dtype()), 0.5), 1.0));
}

void to_f64(WindowBatch& b) {
  for (Tensor* t :
       {&b.images, &b.q, &b.a_prev, &b.dt, &b.q_t, &b.a_t, &b.dt_t, &b.e_t, &b.e_tp1, &b.m_t, &b.m_tp1})
    *t = t->to(DType::F64);
}

bool torch_available() { return std::system("/usr/bin/python3 -c 'import torch' >/dev/null 2>&1") == 0; }

double worst_rel(const Tensor& a, const Tensor& b) {
  std::vector<double> x = a.to_vector(), y = b.to_vector();
  double worst = 0;
  for (size_t i = 0; i < x.size(); ++i)
    worst = std::max(worst, std::abs(x[i] - y[i]) / (1e-6 + std::abs(y[i])));
  return worst;
}
double worst_scaled(const Tensor& a, const Tensor& b) {
  std::vector<double> x = a.to_vector(), y = b.to_vector();
  double worst = 0, scale = 1e-300;
  for (size_t i = 0; i < x.size(); ++i)
    worst = std::max(worst, std::abs(x[i] - y[i])), scale = std::max(scale, std::abs(y[i]));
  return worst / scale;
}

std::string run_reference(const std::string& mode, const std::vector<NamedTensor>& tensors) {
  const std::string in = (dir() / ("ref_" + mode + "_in.safetensors")).string(),
                    out = (dir() / ("ref_" + mode + "_out.safetensors")).string();
  save_safetensors(in, tensors);
  const std::string cmd = std::string("cd ") + WMVS_SOURCE_DIR +
                          "/tests/torch_reference && /usr/bin/python3 policy_ref.py " + kRef + " " + mode +
                          " " + in + " " + out;
  EXPECT_EQ(std::system(cmd.c_str()), 0) << cmd;
  return out;
}

}  // namespace

// ---------------------------------------------------------------------------------------------- policy

TEST(PolicyGradients, InputsAndEveryParameter) {
  const nn::PolicyConfig cfg = nn::PolicyConfig::tiny();
  nn::Policy pi(cfg, 1);
  pi.to(DType::F64);
  Rng rng(2);
  randomize_norms(pi, rng);
  const int64_t B = 2;
  Tensor z = leaf({B, cfg.latent}, 3), zg = leaf({B, cfg.latent}, 4),
         qh = leaf({B, cfg.history + 1, cfg.q_dim}, 5);
  EXPECT_TRUE(gradcheck([&] { return pi.forward(z, zg, qh); }, with(pi.parameters(), {z, zg, qh})));
}

TEST(PolicyStructure, PaperSizeMatchesTorchParameterCountAndLayout) {
  nn::Policy pi(nn::PolicyConfig{}, 0);
  // sum(p.numel() for p in torch_wmvs.Policy().parameters())
  EXPECT_EQ(pi.num_parameters(), 4422151);
  EXPECT_EQ(pi.pos->weight.shape(), (Shape{1, 14, 256}));
  EXPECT_EQ(pi.p_q->weight.shape(), (Shape{256, 7}));
  EXPECT_EQ(pi.head->weight.shape(), (Shape{7, 256}));
  EXPECT_EQ(pi.layers->layers.size(), 8u);
  EXPECT_FALSE(pi.layers->cfg.causal);
  // The normalization buffers only, at identity (the reference has none).
  ASSERT_EQ(pi.named_buffers().size(), 5u);
  for (const NamedTensor& b : pi.named_buffers()) EXPECT_EQ(b.name.rfind("proprio.", 0), 0u) << b.name;
  nn::Policy a(nn::PolicyConfig::tiny(), 7), b(nn::PolicyConfig::tiny(), 7), c(nn::PolicyConfig::tiny(), 8);
  EXPECT_EQ(a.head->weight.to_vector(), b.head->weight.to_vector());
  EXPECT_NE(a.head->weight.to_vector(), c.head->weight.to_vector());
}

TEST(PolicyStructure, BadInputsNameTheShapes) {
  nn::Policy pi(nn::PolicyConfig::tiny(), 1);  // latent 8, history 2 (3 states), q_dim 3
  auto expect = [](const std::function<void()>& f, const char* needle) {
    try {
      f();
      ADD_FAILURE() << "no exception";
    } catch (const std::invalid_argument& e) {
      EXPECT_NE(std::string(e.what()).find(needle), std::string::npos) << e.what();
    }
  };
  const Tensor z = Tensor::zeros({2, 8}), q = Tensor::zeros({2, 3, 3});
  expect([&] { pi.forward(Tensor::zeros({2, 9}), z, q); }, "(2,9)");
  expect([&] { pi.forward(z, z, Tensor::zeros({2, 4, 3})); }, "(2,3,3)");
}

TEST(PolicyTorch, MatchesReferenceInFloat64) {
  if (!fs::exists(kRef))
    GTEST_SKIP() << "reference model " << kRef << " is missing (it lives outside the repository)";
  if (!torch_available()) GTEST_SKIP() << "python3-torch is not installed for /usr/bin/python3";
  nn::Policy pi(nn::PolicyConfig{}, 11);  // paper sizes: the reference classes are hard-wired to them
  pi.to(DType::F64);
  Rng rng(12);
  randomize_norms(pi, rng);
  const int64_t B = 3;
  Tensor z = Tensor::randn({B, 256}, rng, DType::F64).set_requires_grad(),
         zg = Tensor::randn({B, 256}, rng, DType::F64).set_requires_grad(),
         qh = Tensor::randn({B, 11, 7}, rng, DType::F64).set_requires_grad();
  const Tensor probe = Tensor::randn({B, 7}, rng, DType::F64);
  std::vector<NamedTensor> file;
  for (auto& nt : pi.state_dict()) file.push_back({"pparam." + nt.name, nt.tensor});
  for (auto& [n, t] :
       std::vector<std::pair<std::string, Tensor>>{{"z", z}, {"z_g", zg}, {"q_hist", qh}, {"probe", probe}})
    file.push_back({"in." + n, t.detach()});
  const SafetensorsFile ref = load_safetensors(run_reference("policy", file));
  const Tensor a = pi.forward(z, zg, qh);
  sum(mul(a, probe)).backward();
  EXPECT_LT(worst_rel(a, ref.get("a")), 1e-9);
  EXPECT_LT(worst_scaled(z.grad(), ref.get("grad_in.z")), 1e-9);
  EXPECT_LT(worst_scaled(zg.grad(), ref.get("grad_in.z_g")), 1e-9);
  EXPECT_LT(worst_scaled(qh.grad(), ref.get("grad_in.q_hist")), 1e-9);
  for (auto& nt : pi.named_parameters()) {
    ASSERT_TRUE(ref.has("grad." + nt.name)) << nt.name;
    EXPECT_LT(worst_scaled(nt.tensor.grad(), ref.get("grad." + nt.name)), 1e-9) << "gradient of " << nt.name;
  }
}

// The whole Stage 2 objective against the reference's stage2_loss (every mask 1, σ = 1): same value, same
// policy gradients, and no gradient reaches the frozen world model on either side.
TEST(Stage2Torch, LossAndPolicyGradientsMatchReferenceInFloat64) {
  if (!fs::exists(kRef))
    GTEST_SKIP() << "reference model " << kRef << " is missing (it lives outside the repository)";
  if (!torch_available()) GTEST_SKIP() << "python3-torch is not installed for /usr/bin/python3";
  const nn::WorldModelConfig wcfg;
  nn::WorldModel wm(wcfg, 21);
  nn::Policy pi(nn::PolicyConfig{}, 22);
  wm.to(DType::F64), pi.to(DType::F64);
  Rng rng(23);
  randomize_norms(wm, rng), randomize_norms(pi, rng);
  wm.freeze();
  const int64_t B = 2, T = wcfg.tokens(), C = wcfg.in_channels, S = wcfg.image_size;
  auto r = [&](const Shape& s, double scale = 1.0) { return Tensor::randn(s, rng, DType::F64, scale); };
  const Tensor frames = r({B, T, C, S, S}), goal = r({B, C, S, S});
  const Tensor q = r({B, T, 7}), a_prev = r({B, T, 7}), dt = Tensor::full({B, T, 1}, 0.05, DType::F64);
  // Small logged actions and labels keep the samples on both sides of the smooth-L1 and hinge kinks.
  const Tensor a_D = r({B, 7}, 0.5), dt_t = Tensor::full({B, 1}, 0.2, DType::F64), e_t = r({B, 4}, 0.3),
               e_tp1 = r({B, 4});
  // Our batch: B·T frames then B goals; token t+1 of each sample is unused by Stage 2 (it points at frame t).
  WindowBatch b;
  b.B = B, b.L = T;
  b.images = concat({frames.reshape({B * T, C, S, S}), goal}, 0);
  std::vector<int64_t> rows, goals;
  for (int64_t s = 0; s < B; ++s) {
    for (int64_t j = 0; j <= T; ++j) rows.push_back(s * T + std::min(j, T - 1));
    goals.push_back(B * T + s);
  }
  b.token_rows = Index(rows), b.goal_rows = Index(goals);
  b.q = concat({q, q.narrow(1, T - 1, 1)}, 1), b.a_prev = concat({a_prev, a_prev.narrow(1, T - 1, 1)}, 1);
  b.dt = concat({dt, dt.narrow(1, T - 1, 1)}, 1);
  b.q_t = q.select(1, T - 1).contiguous(), b.a_t = a_D, b.dt_t = dt_t, b.e_t = e_t, b.e_tp1 = e_tp1;
  b.m_t = Tensor::ones({B, 1}, DType::F64), b.m_tp1 = Tensor::ones({B, 1}, DType::F64);

  std::vector<NamedTensor> file;
  for (auto& nt : pi.state_dict()) file.push_back({"pparam." + nt.name, nt.tensor});
  for (auto& nt : wm.state_dict()) file.push_back({"param." + nt.name, nt.tensor});
  for (auto& [n, t] : std::vector<std::pair<std::string, Tensor>>{{"frames", frames},
                                                                  {"goal", goal},
                                                                  {"q", q},
                                                                  {"a_prev", a_prev},
                                                                  {"dt", dt},
                                                                  {"a_D", a_D},
                                                                  {"dt_t", dt_t},
                                                                  {"e_t", e_t},
                                                                  {"e_tp1", e_tp1}})
    file.push_back({"in." + n, t});
  const SafetensorsFile ref = load_safetensors(run_reference("stage2", file));

  const Stage2Outputs o = stage2_forward(wm, pi, b, Stage2LossConfig{});
  o.loss.backward();
  EXPECT_NEAR(o.loss.item(), ref.get("loss").to_vector()[0], 1e-9 * std::abs(ref.get("loss").to_vector()[0]));
  for (auto& nt : pi.named_parameters()) {
    ASSERT_TRUE(nt.tensor.grad().defined()) << nt.name;
    EXPECT_LT(worst_scaled(nt.tensor.grad(), ref.get("grad." + nt.name)), 1e-8) << "gradient of " << nt.name;
  }
  for (auto& nt : wm.named_parameters()) EXPECT_FALSE(nt.tensor.grad().defined()) << nt.name;
}

// ---------------------------------------------------------------------------------------------- loss

TEST(Stage2Loss, ContractGradientThroughTheFrozenWorldModelMatchesFiniteDifferences) {
  nn::WorldModel wm(tiny_model(), 1);
  nn::Policy pi(tiny_policy(), 2);
  wm.to(DType::F64), pi.to(DType::F64);
  Rng rng(3);
  randomize_norms(pi, rng);
  wm.freeze();
  WindowBatch b = make_batch(train_set(), {{0, 0, -1}, {0, 4, -1}, {1, 2, -1}, {2, 1, -1}}, 10);
  to_f64(b);
  // Labels at the goal leave only the slack ε as the hinge's bound, so every hinge is active and the check
  // sees the gradient through all K steps.
  b.e_t = mul(b.e_t, 0.0);
  b.m_t = Tensor::ones({b.B, 1}, DType::F64);
  const Stage2Latents z = stage2_latents(wm, b);
  Stage2LossConfig cfg;
  std::vector<Tensor> wrt;
  for (const NamedTensor& p : pi.named_parameters())
    if (p.name == "head.bias" || p.name == "p_e.bias" || p.name == "p_q.bias" || p.name == "norm.weight" ||
        p.name == "layers.0.ff2.bias")
      wrt.push_back(p.tensor);
  ASSERT_EQ(wrt.size(), 5u) << "parameter names changed";
  const Stage2Outputs o = stage2_forward(wm, pi, b, cfg, &z);
  ASSERT_GT(o.l_contract.item(), 0);
  EXPECT_TRUE(
      gradcheck([&] { return stage2_forward(wm, pi, b, cfg, &z).l_contract; }, wrt, {1e-6, 1e-8, 1e-5}));
  EXPECT_TRUE(gradcheck([&] { return stage2_forward(wm, pi, b, cfg, &z).loss; }, {wrt[0], wrt[1]},
                        {1e-6, 1e-8, 1e-5}));
  // The latents from the frozen encoder are the ones stage2_forward computes itself.
  EXPECT_EQ(stage2_forward(wm, pi, b, cfg).loss.item(), stage2_forward(wm, pi, b, cfg, &z).loss.item());
  for (const NamedTensor& p : wm.named_parameters()) EXPECT_FALSE(p.tensor.grad().defined()) << p.name;
}

// K, ρ and ε are the configured ones: L_contract equals the hinge computed by hand from the imagined
// distances; K = 1 and K = 3 give different objectives; a sample with m_t = 0 enters neither servo term.
TEST(Stage2Loss, NormalizedPolicyReadsAndWritesTrainingUnitsAndBCComparesInThem) {
  nn::WorldModel wm(tiny_model(), 4);
  wm.freeze();
  nn::Policy plain(tiny_policy(), 5), pi(tiny_policy(), 5);
  fit_policy_norm(pi, train_set());
  const WindowBatch b = make_batch(train_set(), {{0, 1, -1}, {1, 3, -1}, {2, 0, -1}}, 10);
  const Stage2Latents z = stage2_latents(wm, b);
  const Tensor q_hist = b.q.narrow(1, 0, b.L);
  // π(q) = head((q − μ)/σ_q) · rms(a): the same weights as an unnormalized policy fed normalized joints.
  const Tensor unit = plain.forward(z.z_t, z.z_g, pi.proprio->q(q_hist));
  const Tensor a = pi.forward(z.z_t, z.z_g, q_hist);
  const std::vector<double> u = unit.to_vector(), av = a.to_vector(),
                            scale = pi.proprio->action_scale.to_vector();
  for (size_t i = 0; i < u.size(); ++i)
    EXPECT_NEAR(av[i], u[i] / scale[i % 7], 1e-6 * std::abs(av[i]) + 1e-9);
  // L_BC in those units: smooth-L1 of (a_0 − a_t)·(1/rms(a)).
  const Stage2LossConfig cfg;
  const Stage2Outputs o = stage2_forward(wm, pi, b, cfg, &z);
  const std::vector<double> a0 = o.a0.to_vector(), at = b.a_t.to_vector();
  double want = 0;
  for (size_t i = 0; i < a0.size(); ++i) {
    const double d = std::abs(a0[i] - at[i]) * scale[i % 7];
    want += d < cfg.beta ? 0.5 * d * d / cfg.beta : d - 0.5 * cfg.beta;
  }
  EXPECT_NEAR(o.l_bc.item(), want / double(a0.size()), 1e-6);
}

TEST(Stage2Loss, HorizonRateAndSlackAreTheConfiguredOnes) {
  nn::WorldModel wm(tiny_model(), 4);
  nn::Policy pi(tiny_policy(), 5);
  wm.freeze();
  WindowBatch b = make_batch(train_set(), {{0, 1, -1}, {1, 3, -1}, {2, 0, -1}, {3, 2, -1}}, 10);
  // Labels scaled so that d(e_t) is of the order of the untrained model's d(ê_k): the hinges are active for
  // some (sample, k) and not for others, and every setting below moves the bound across some of them.
  b.e_t = mul(b.e_t, 0.15).contiguous();
  const Stage2Latents z = stage2_latents(wm, b);
  auto by_hand = [&](const Stage2Outputs& o, const Stage2LossConfig& c) {
    const std::vector<double> d = o.d_hat.to_vector(), dt = o.d_t.to_vector(), m = b.m_t.to_vector();
    double sum = 0, n = 0;
    for (int64_t s = 0; s < b.B; ++s) {
      if (m[s] == 0) continue;
      for (int k = 1; k <= c.K; ++k)
        sum += std::max(0.0, d[s * (c.K + 1) + k] - (std::pow(c.rho, k) * dt[s] + c.epsilon));
      n += c.K;
    }
    return sum / n;
  };
  // d(e_t) by hand from the labels.
  Stage2LossConfig c3;
  const Stage2Outputs o3 = stage2_forward(wm, pi, b, c3, &z);
  for (int64_t s = 0; s < b.B; ++s) {
    double ss = 0;
    for (int c = 0; c < 4; ++c) ss += std::pow(b.e_t.data<float>()[s * 4 + c], 2);
    EXPECT_NEAR(o3.d_t.to_vector()[s], std::sqrt(ss / 4), 1e-5);
  }
  ASSERT_GT(b.m_t.to_vector()[0] + b.m_t.to_vector()[1] + b.m_t.to_vector()[2] + b.m_t.to_vector()[3], 0);
  EXPECT_NEAR(o3.l_contract.item(), by_hand(o3, c3), 1e-6);
  // Each of these settings changes the hinge; the loss follows the hand computation.
  for (auto edit : std::vector<std::function<void(Stage2LossConfig&)>>{
           [](Stage2LossConfig& c) { c.K = 1; }, [](Stage2LossConfig& c) { c.rho = 0.5; },
           [](Stage2LossConfig& c) { c.epsilon = 0.3; }, [](Stage2LossConfig& c) { c.K = 5, c.rho = 0.7; }}) {
    Stage2LossConfig c = c3;
    edit(c);
    const Stage2Outputs o = stage2_forward(wm, pi, b, c, &z);
    ASSERT_EQ(o.d_hat.size(1), c.K + 1);
    EXPECT_NEAR(o.l_contract.item(), by_hand(o, c), 1e-6);
    EXPECT_NE(o.l_contract.item(), o3.l_contract.item());
  }
  Stage2LossConfig c1 = c3;
  c1.K = 1;
  const Stage2Outputs o1 = stage2_forward(wm, pi, b, c1, &z);
  EXPECT_NE(o1.loss.item(), o3.loss.item());
  // The first imagined step is the same whatever K: a_0, ê_1 and L_BC, L_next do not depend on K.
  EXPECT_EQ(o1.a0.to_vector(), o3.a0.to_vector());
  EXPECT_EQ(o1.l_next.item(), o3.l_next.item());
  // K = 1: L_near by hand = mean over valid samples of mean_j(a_0j²)·exp(−d(e_t)/0.1).
  {
    const std::vector<double> a = o1.a0.to_vector(), dt = o1.d_t.to_vector(), m = b.m_t.to_vector();
    double sum = 0, n = 0;
    for (int64_t s = 0; s < b.B; ++s) {
      if (m[s] == 0) continue;
      double sq = 0;
      for (int j = 0; j < 7; ++j) sq += a[s * 7 + j] * a[s * 7 + j];
      sum += sq / 7 * std::exp(-dt[s] / 0.1), ++n;
    }
    EXPECT_NEAR(o1.l_near.item(), sum / n, 1e-7);
  }
  // The total is the configured weighting of the terms.
  Stage2LossConfig w = c3;
  w.lambda_n = 0.3, w.lambda_c = 2.0, w.lambda_0 = 0.7;
  const Stage2Outputs ow = stage2_forward(wm, pi, b, w, &z);
  EXPECT_NEAR(ow.loss.item(),
              ow.l_bc.item() + 0.3 * ow.l_next.item() + 2.0 * ow.l_contract.item() + 0.7 * ow.l_near.item(),
              1e-6);
  // A sample whose current label is invalid does not enter the servo terms, whatever its label says.
  WindowBatch p = b;
  p.e_t = b.e_t.clone(), p.m_t = b.m_t.clone();
  p.m_t.data<float>()[1] = 0;
  WindowBatch q = p;
  q.e_t = p.e_t.clone();
  for (int c = 0; c < 4; ++c) q.e_t.data<float>()[4 + c] = 1e3f;
  const Stage2Outputs op = stage2_forward(wm, pi, p, c3, &z), oq = stage2_forward(wm, pi, q, c3, &z);
  EXPECT_EQ(op.l_contract.item(), oq.l_contract.item());
  EXPECT_EQ(op.l_near.item(), oq.l_near.item());
}

// The frozen world model: a few Stage 2 steps with AdamW on the policy leave every world-model tensor
// bit-identical and without gradient, while the policy moves.
TEST(Stage2Frozen, WorldModelBitIdenticalAfterTrainingSteps) {
  const Stage2Config cfg = load_stage2_config(write_config("frozen"));
  auto reader = data::FeatureDatasetReader::open(features_path());
  std::string id;
  const auto wm =
      load_frozen_world_model(cfg, cfg.world_model_path, dataset_fingerprint(reader->info()), &id);
  EXPECT_EQ(id, file_hash(cfg.world_model_path));
  std::vector<std::vector<float>> before;
  for (const NamedTensor& t : wm->state_dict()) before.push_back(t.tensor.contiguous().to_floats());
  nn::Policy pi(cfg.policy, 1);
  const std::vector<float> head0 = pi.head->weight.to_floats();
  AdamW opt(pi.param_refs(), AdamWOptions{1e-2});
  const auto batches = epoch_batches(train_set(), 8, 4, 1, 0);
  for (size_t i = 0; i < 3 && i < batches.size(); ++i) {
    opt.zero_grad();
    stage2_forward(*wm, pi, make_batch(train_set(), batches[i], 10), cfg.loss).loss.backward();
    for (const NamedTensor& t : wm->named_parameters()) ASSERT_FALSE(t.tensor.grad().defined()) << t.name;
    opt.step();
  }
  size_t i = 0;
  for (const NamedTensor& t : wm->state_dict())
    EXPECT_EQ(t.tensor.contiguous().to_floats(), before[i++]) << t.name;
  EXPECT_NE(pi.head->weight.to_floats(), head0);
}

// The latents Stage 2 trains on come from a cache built once; they must be the frozen world model's on the
// batch itself, and the cache must refuse what it does not hold (hindsight goals, shifts, other windows).
TEST(Stage2LatentCache, LatentsAreTheWorldModelsOnTheBatchAndOnlyLoggedWindowsAreCovered) {
  nn::WorldModel wm(tiny_model(), 3);
  wm.freeze();
  wm.eval();
  nn::Policy pi(tiny_policy(), 4);
  const Stage2LatentCache cache(wm, train_set(), 7);  // 7: batches cross trajectory boundaries
  EXPECT_EQ(cache.windows(), int64_t(train_set().all_windows().size()));
  EXPECT_EQ(cache.bytes(), (cache.windows() + int64_t(train_set().trajectories.size())) * 16 * 4);
  const auto batches = epoch_batches(train_set(), 8, 4, 1, 0);
  ASSERT_GE(batches.size(), 3u);
  for (size_t i = 0; i < 3; ++i) {
    ASSERT_TRUE(cache.covers(batches[i]));
    const WindowBatch b = make_batch(train_set(), batches[i], 10);
    const Stage2Latents direct = stage2_latents(wm, b), cached = cache.gather(batches[i]);
    ASSERT_EQ(cached.z_t.shape(), direct.z_t.shape());
    ASSERT_EQ(cached.z_g.shape(), direct.z_g.shape());
    const std::vector<float> zt = direct.z_t.to_floats(), zt_c = cached.z_t.to_floats();
    const std::vector<float> zg = direct.z_g.to_floats(), zg_c = cached.z_g.to_floats();
    for (size_t k = 0; k < zt.size(); ++k) ASSERT_NEAR(zt_c[k], zt[k], 1e-5 * (1 + std::abs(zt[k]))) << k;
    for (size_t k = 0; k < zg.size(); ++k) ASSERT_NEAR(zg_c[k], zg[k], 1e-5 * (1 + std::abs(zg[k]))) << k;
    // The batch made without images, on the cached latents, gives the loss of the batch with images.
    const WindowBatch lean = make_batch(train_set(), batches[i], 10, /*with_images=*/false);
    EXPECT_FALSE(lean.images.defined());
    const Stage2LossConfig cfg;
    EXPECT_NEAR(stage2_forward(wm, pi, lean, cfg, &cached).loss.item(),
                stage2_forward(wm, pi, b, cfg).loss.item(), 1e-5);
    EXPECT_THROW(stage2_forward(wm, pi, lean, cfg), std::invalid_argument);
  }
  bool hindsight_seen = false;
  for (const auto& batch : epoch_batches(train_set(), 8, 4, 1, 0, /*hindsight_probability=*/1.0)) {
    hindsight_seen = true;
    EXPECT_FALSE(cache.covers(batch));
    EXPECT_THROW(cache.gather(batch), std::invalid_argument);
  }
  EXPECT_TRUE(hindsight_seen);
  std::vector<WindowRef> shifted = batches[0];
  shifted.back().goal_shift_y = 1;
  EXPECT_FALSE(cache.covers(shifted));
  std::vector<WindowRef> outside = batches[0];
  outside[0].t = int32_t(train_set().trajectories[size_t(outside[0].traj)].frames - 1);  // no t+1 frame
  EXPECT_FALSE(cache.covers(outside));
  outside[0] = {int32_t(train_set().trajectories.size()), 0, -1};
  EXPECT_FALSE(cache.covers(outside));
  EXPECT_FALSE(cache.covers({}));
}

// Nothing but model inputs and labels reaches the Stage 2 loss: poisoning every other field of the feature
// file and the labels of invalid frames leaves it bit-identical.
TEST(Stage2Inputs, PoisonedDiagnosticsNeverReachTheLoss) {
  auto reader = data::FeatureDatasetReader::open(features_path());
  const int64_t index = reader->info().split.train[0];
  const data::FeatureTrajectory clean = reader->read(index);
  data::FeatureTrajectory poisoned = clean;
  for (auto& w : poisoned.warp) w.fill(NAN);
  for (auto& m : poisoned.matches) m = -7;
  for (auto& m : poisoned.inliers) m = 1 << 30;
  for (auto& r : poisoned.reassociated) r = 1;
  poisoned.goal_reference = {NAN, NAN};
  poisoned.goal_mask_png.assign(10, 0xff);
  for (size_t k = 0; k < poisoned.e.size(); ++k)
    if (!poisoned.valid[k]) poisoned.e[k] = {NAN, 1e9, -1e9, NAN};
  TrajectorySet a, b;
  a.sigma = b.sigma = reader->info().sigma;
  a.channels = b.channels = 33, a.size = b.size = 32;
  a.trajectories.push_back(ModelData::from_features(clean, index, ActionSource::kFiniteDifference, a.sigma));
  b.trajectories.push_back(
      ModelData::from_features(poisoned, index, ActionSource::kFiniteDifference, b.sigma));
  const std::vector<WindowRef> w = a.all_windows();
  nn::WorldModel wm(tiny_model(), 4);
  wm.freeze();
  nn::Policy pi(tiny_policy(), 5);
  const Stage2Outputs x = stage2_forward(wm, pi, make_batch(a, w, 10), {}),
                      y = stage2_forward(wm, pi, make_batch(b, w, 10), {});
  EXPECT_TRUE(std::isfinite(x.loss.item()));
  EXPECT_EQ(x.loss.item(), y.loss.item());
  EXPECT_EQ(x.d_hat.to_vector(), y.d_hat.to_vector());
}

// ---------------------------------------------------------------------------------------------- runs

TEST(Stage2Train, SameSeedSameWeightsAKilledRunResumesExactlyAndEvalReports) {
  const std::string cfg = write_config("det");
  int code = 0;
  const std::string wm_file = (dir() / "wm/best.safetensors").string();
  const std::string wm_before = wm::testing::read_file(wm_file);
  // Run "a" uses the config's own out (eval-table reads runs from there), the others --out.
  const std::string a = fresh("run_det");
  std::string log = cli("train --config " + cfg, &code);
  ASSERT_EQ(code, 0) << log;
  log = cli("train --config " + cfg + " --out " + fresh("b"), &code);
  ASSERT_EQ(code, 0) << log;
  expect_same_tensors(a + "/best.safetensors", (dir() / "b/best.safetensors").string());
  expect_same_tensors(a + "/checkpoint.safetensors", (dir() / "b/checkpoint.safetensors").string());
  EXPECT_TRUE(fs::exists(a + "/curves.png"));
  EXPECT_EQ(wm_before, wm::testing::read_file(wm_file));
  // The checkpoint holds the policy and its optimizer state only; its fingerprint names the world model.
  {
    const SafetensorsFile f = load_safetensors(a + "/checkpoint.safetensors");
    nn::Policy pi(tiny_policy(), 0);
    std::set<std::string> names, state;  // parameters; parameters and buffers (the ProprioNorm statistics)
    for (const NamedTensor& t : pi.named_parameters()) names.insert(t.name);
    for (const NamedTensor& t : pi.state_dict()) state.insert(t.name);
    int model = 0, optim = 0;
    for (const NamedTensor& t : f.tensors) {
      const bool m = t.name.rfind("model.", 0) == 0, o = t.name.rfind("optim.", 0) == 0;
      ASSERT_TRUE(m || o) << t.name;
      if (m) {
        EXPECT_TRUE(state.count(t.name.substr(6))) << t.name;
        ++model;
      }
      if (o && t.name != "optim.step") {
        bool policy_param = false;
        for (const std::string& n : names) policy_param |= t.name.find(n) != std::string::npos;
        EXPECT_TRUE(policy_param) << t.name;
        EXPECT_EQ(t.name.find("adapter"), std::string::npos) << t.name;
        EXPECT_EQ(t.name.find("encoder"), std::string::npos) << t.name;
        ++optim;
      }
    }
    EXPECT_EQ(model, int(state.size()));
    EXPECT_GT(optim, 0);
    const CheckpointMeta meta = read_checkpoint_meta(f.metadata, "checkpoint");
    EXPECT_EQ(meta.stage, "stage2");
    EXPECT_EQ(meta.fingerprint.value("world_model", ""), file_hash(wm_file));
  }

  // Killed (SIGKILL) right after step 5: the last checkpoint is at step 3, mid-epoch.
  const std::string c = fresh("c");
  log = cli("train --config " + cfg + " --out " + c, &code, "WMVS_FAULT_KILL_AFTER_STEP=5 ");
  ASSERT_EQ(code, 128 + SIGKILL) << log;
  log = cli("train --config " + cfg + " --out " + c + " --resume", &code);
  ASSERT_EQ(code, 0) << log;
  expect_same_tensors(a + "/checkpoint.safetensors", c + "/checkpoint.safetensors");
  expect_same_tensors(a + "/best.safetensors", c + "/best.safetensors");
  EXPECT_EQ(wm::testing::read_file(a + "/metrics.jsonl"), wm::testing::read_file(c + "/metrics.jsonl"));

  // Another seed gives other weights.
  const std::string other = write_config("seed6", [](nlohmann::json& j) { j["train"]["seed"] = 6; });
  fresh("run_seed6");
  log = cli("train --config " + other, &code);
  ASSERT_EQ(code, 0) << log;
  EXPECT_NE(wm::testing::read_file(a + "/best.safetensors"),
            wm::testing::read_file((dir() / "run_seed6/best.safetensors").string()));

  // Evaluation: the baseline rows match an independent computation from the feature file.
  log = cli("eval --config " + cfg + " --split test", &code);
  ASSERT_EQ(code, 0) << log;
  EXPECT_NE(log.find("zero action"), std::string::npos) << log;
  EXPECT_NE(log.find("contracting"), std::string::npos) << log;
  const nlohmann::json r = nlohmann::json::parse(wm::testing::read_file(a + "/eval_test.json"));
  EXPECT_TRUE(fs::exists(a + "/eval_test.md"));
  auto reader = data::FeatureDatasetReader::open(features_path());
  const TrajectorySet test =
      TrajectorySet::load(*reader, reader->info().split.test, ActionSource::kFiniteDifference);
  const TrajectorySet train = train_set();
  std::array<double, 7> mean{};
  int64_t n_train = 0;
  for (const ModelData& d : train.trajectories)
    for (int64_t t = 0; t + 1 < d.frames; ++t, ++n_train)
      for (int j = 0; j < 7; ++j) mean[j] += d.a_prev[(t + 1) * 7 + j];
  for (double& m : mean) m /= double(n_train);
  double abs_zero = 0, abs_mean = 0;
  int64_t n = 0, n_valid = 0;
  for (const ModelData& d : test.trajectories)
    for (int64_t t = 0; t + 1 < d.frames; ++t, ++n) {
      n_valid += d.valid[t];
      for (int j = 0; j < 7; ++j) {
        abs_zero += std::abs(d.a_prev[(t + 1) * 7 + j]);
        abs_mean += std::abs(d.a_prev[(t + 1) * 7 + j] - mean[j]);
      }
    }
  ASSERT_GT(n, 0);
  EXPECT_EQ(int64_t(r["windows"]), n);
  EXPECT_NEAR(double(r["action"]["zero"]["mae_mean"]), abs_zero / double(7 * n), 1e-5);
  EXPECT_NEAR(double(r["action"]["mean"]["mae_mean"]), abs_mean / double(7 * n), 1e-5);
  EXPECT_EQ(int64_t(r["contraction"]["policy"]["samples"]), n_valid);
  const double share = r["contraction"]["policy"]["contracting_share"];
  EXPECT_GE(share, 0.0);
  EXPECT_LE(share, 1.0);

  // Several runs in one table.
  const std::string table = (dir() / "table.md").string();
  fs::remove(table);
  log = cli("eval-table --split test --table " + table + " " + cfg + " " + other, &code);
  ASSERT_EQ(code, 0) << log;
  const std::string t = wm::testing::read_file(table);
  EXPECT_NE(t.find(cfg), std::string::npos) << t;
  EXPECT_NE(t.find(other), std::string::npos) << t;
}

TEST(Stage2Train, BadConfigsAndMismatchedWorldModelsAreRefusedWithTheReason) {
  int code = 0;
  std::string log = cli(
      "train --config " + write_config("typo", [](nlohmann::json& j) { j["loss"]["rhoo"] = 0.5; }), &code);
  EXPECT_NE(code, 0);
  EXPECT_NE(log.find("rhoo"), std::string::npos) << log;
  log = cli(
      "train --config " + write_config("typo2", [](nlohmann::json& j) { j["world_model"]["weight"] = "x"; }),
      &code);
  EXPECT_NE(code, 0);
  EXPECT_NE(log.find("world_model.weight"), std::string::npos) << log;
  // The Stage 1 checkpoint is missing.
  log = cli("train --config " + write_config("nowm",
                                             [](nlohmann::json& j) {
                                               j["world_model"]["weights"] = "/nonexistent/best.safetensors";
                                             }),
            &code);
  EXPECT_NE(code, 0);
  EXPECT_NE(log.find("/nonexistent/best.safetensors"), std::string::npos) << log;
  // The policy's latent differs from the world model's.
  log = cli("train --config " + write_config("latent", [](nlohmann::json& j) { j["policy"]["latent"] = 32; }),
            &code);
  EXPECT_NE(code, 0);
  EXPECT_NE(log.find("policy.latent"), std::string::npos) << log;
  EXPECT_NE(log.find("16"), std::string::npos) << log;
  // Weights of another stage or another model size in place of the world model.
  const std::string sized =
      write_stage1_config("stage1_ff64", "wm", 5, [](nlohmann::json& j) { j["model"]["ff"] = 64; });
  log = cli("train --config " + write_config("wmsize",
                                             [&](nlohmann::json& j) {
                                               j["world_model"]["config"] =
                                                   fs::path(sized).filename().string();
                                             }),
            &code);
  EXPECT_NE(code, 0);
  EXPECT_NE(log.find("model sizes"), std::string::npos) << log;
  const std::string cfg = write_config("one", [](nlohmann::json& j) { j["train"]["max_epochs"] = 1; });
  const std::string out = fresh("r");
  log = cli("train --config " + cfg + " --out " + out, &code);
  ASSERT_EQ(code, 0) << log;
  log = cli("train --config " + cfg + " --out " + fresh("r2") + " --world-model " + out + "/best.safetensors",
            &code);
  EXPECT_NE(code, 0);
  EXPECT_NE(log.find("stage2 weights, expected stage1"), std::string::npos) << log;
  // Resuming or evaluating against a different world model (another Stage 1 seed) is refused.
  const std::string other_wm = write_stage1_config("stage1_seed9", "wm_seed9", 9);
  fs::remove_all(dir() / "wm_seed9");
  log = cli("train --config " + other_wm, &code);
  ASSERT_EQ(code, 0) << log;
  const std::string other_weights = (dir() / "wm_seed9/best.safetensors").string();
  const std::string before = wm::testing::read_file(out + "/checkpoint.safetensors");
  log = cli("train --config " + cfg + " --out " + out + " --resume --world-model " + other_weights, &code);
  EXPECT_NE(code, 0);
  EXPECT_NE(log.find("world_model"), std::string::npos) << log;
  EXPECT_EQ(before, wm::testing::read_file(out + "/checkpoint.safetensors"));
  log = cli("eval --config " + cfg + " --out " + out + " --split val --world-model " + other_weights, &code);
  EXPECT_NE(code, 0);
  EXPECT_NE(log.find("world_model"), std::string::npos) << log;
  // Resuming with a changed Stage 2 config is refused.
  const std::string changed = write_config("one_b", [](nlohmann::json& j) {
    j["train"]["max_epochs"] = 1;
    j["loss"]["epsilon"] = 0.05;
  });
  log = cli("train --config " + changed + " --out " + out + " --resume", &code);
  EXPECT_NE(code, 0);
  EXPECT_NE(log.find("different config"), std::string::npos) << log;
  // A Stage 2 config given to a Stage 1 reader and vice versa.
  EXPECT_THROW(load_stage1_config(cfg), ConfigError);
  EXPECT_THROW(load_stage2_config(stage1_config()), ConfigError);
}

TEST(Stage2Configs, ShippedConfigsLoadAndTheAblationsChangeWhatTheySay) {
  const std::string root = std::string(WMVS_SOURCE_DIR) + "/configs/";
  for (const std::string set : {"quick", "paper"}) {
    const Stage2Config full = load_stage2_config(root + set + "/stage2.json");
    EXPECT_EQ(full.policy.latent, full.world_model.model.latent) << set;
    EXPECT_EQ(full.loss.K, 3);
    EXPECT_DOUBLE_EQ(full.loss.rho, 0.9);
    EXPECT_DOUBLE_EQ(full.loss.epsilon, 0.02);
    EXPECT_DOUBLE_EQ(full.loss.lambda_0, 0.05);
    EXPECT_TRUE(full.predicted_error_gain);
    EXPECT_EQ(full.world_model_path, "runs/" + set + "/stage1/best.safetensors");
    EXPECT_FALSE(full.world_model.model.mask_moments) << set << ": the variant is not the default";
    const Stage2Config fea = load_stage2_config(root + set + "/stage2_no_future_alignment.json");
    EXPECT_EQ(fea.world_model.loss.lambda_f, 0.0);
    EXPECT_EQ(fea.world_model_path, "runs/" + set + "/stage1_no_future_alignment/best.safetensors");
    EXPECT_EQ(fea.out, "runs/" + set + "/stage2_no_future_alignment");
    EXPECT_EQ(fea.loss.lambda_c, 1.0);
    const Stage2Config bc = load_stage2_config(root + set + "/stage2_bc_only.json");
    EXPECT_EQ(bc.loss.lambda_n + bc.loss.lambda_c + bc.loss.lambda_0, 0.0);
    EXPECT_EQ(bc.world_model_path, full.world_model_path);
    const Stage2Config neg = load_stage2_config(root + set + "/stage2_no_error_guidance.json");
    EXPECT_EQ(neg.world_model.loss.lambda_e + neg.world_model.loss.lambda_f, 0.0);
    EXPECT_EQ(neg.loss.lambda_n + neg.loss.lambda_c + neg.loss.lambda_0, 0.0);
    EXPECT_FALSE(neg.predicted_error_gain);
    EXPECT_EQ(neg.world_model_path, "runs/" + set + "/stage1_no_error_supervision/best.safetensors");
  }
  const Stage2Config moments = load_stage2_config(root + "quick/stage2_mask_moments.json");
  EXPECT_TRUE(moments.world_model.model.mask_moments);
  EXPECT_EQ(moments.world_model_path, "runs/quick/stage1_mask_moments/best.safetensors");
  EXPECT_EQ(moments.out, "runs/quick/stage2_mask_moments");
  const Stage2Config paper = load_stage2_config(root + "paper/stage2.json");
  EXPECT_EQ(paper.loop.max_epochs, 5000);
  EXPECT_EQ(paper.loop.patience, 200);
  EXPECT_EQ(paper.policy.layers, 8);
  EXPECT_EQ(paper.policy.latent, 256);
}
