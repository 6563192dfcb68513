// The WM-VS world-model modules: gradients at tiny sizes, the paper-size parameter layout, seeding, the
// fixed anchor projection, input validation, and a float64 cross-check against the PyTorch reference.
#include <gtest/gtest.h>

#include <cstdlib>
#include <filesystem>
#include <functional>
#include <string>

#include "core/autograd.h"
#include "core/ops/elementwise.h"
#include "core/ops/reduce.h"
#include "core/optim.h"
#include "core/safetensors.h"
#include "gradcheck.h"
#include "nn/world_model.h"

using namespace wm;
using namespace wm::nn;
using wm::testing::gradcheck;
using wm::testing::leaf;

namespace {

std::vector<Tensor> with(std::vector<Tensor> a, std::initializer_list<Tensor> b) {
  a.insert(a.end(), b.begin(), b.end());
  return a;
}

// Norm layers start at weight 1, bias 0; random values make a swapped or ignored affine term visible.
void randomize_norms(Module& m, Rng& rng) {
  NoGradGuard ng;
  for (auto& nt : m.named_parameters())
    if (nt.name.find("norm") != std::string::npos || nt.name.find("gn") != std::string::npos)
      nt.tensor.copy_(add(mul(Tensor::randn(nt.tensor.shape(), rng, nt.tensor.dtype()), 0.5), 1.0));
}

void expect_invalid(const std::function<void()>& f, std::initializer_list<const char*> needles) {
  try {
    f();
    ADD_FAILURE() << "no exception";
  } catch (const std::invalid_argument& e) {
    std::string m = e.what();
    for (const char* n : needles) EXPECT_NE(m.find(n), std::string::npos) << "'" << n << "' not in: " << m;
  }
}

bool torch_available() { return std::system("/usr/bin/python3 -c 'import torch' >/dev/null 2>&1") == 0; }

}  // namespace

// ---------------------------------------------------------------------------------------------- gradients

TEST(WorldModelGradients, VisualAdapter) {
  WorldModelConfig cfg = WorldModelConfig::tiny();
  Rng rng(1);
  VisualAdapter adapter(cfg, rng);
  adapter.to(DType::F64);
  randomize_norms(adapter, rng);
  Tensor x = leaf({2, cfg.in_channels, cfg.image_size, cfg.image_size}, 2);  // (2,3,8,8)
  EXPECT_TRUE(gradcheck([&] { return adapter.forward(x); }, with(adapter.parameters(), {x})));
}

// With the mask-moment branch; the mask channel is kept positive (a mask's mass is never negative), and the
// other channels stay N(0, 1).
TEST(WorldModelGradients, VisualAdapterWithMaskMoments) {
  WorldModelConfig cfg = WorldModelConfig::tiny();
  cfg.mask_moments = true;
  Rng rng(1);
  VisualAdapter adapter(cfg, rng);
  adapter.to(DType::F64);
  randomize_norms(adapter, rng);
  Tensor x = leaf({2, cfg.in_channels, cfg.image_size, cfg.image_size}, 2);
  {
    NoGradGuard ng;
    x.narrow(1, cfg.in_channels - 1, 1)
        .copy_(Tensor::uniform({2, 1, cfg.image_size, cfg.image_size}, rng, 0.2, 1.0, DType::F64));
  }
  EXPECT_TRUE(gradcheck([&] { return adapter.forward(x); }, with(adapter.parameters(), {x})));
}

// The shape summary against closed forms: a square of side a turned by θ about (u₀, v₀), drawn with
// fractional coverage on a fine grid, has its centroid at (u₀, v₀), area a², no 2nd harmonic, and its
// 4th-harmonic angle at 4θ + π (its corners, at θ + 45°, dominate); a 2:1 rectangle has its 2nd-harmonic
// angle at 2θ.
TEST(WorldModelStructure, MaskMomentsReadPositionScaleAndRotation) {
  const int64_t S = 64, sub = 8;
  auto draw = [&](double u0, double v0, double half_w, double half_h, double theta) {
    std::vector<double> m(size_t(S * S), 0.0);
    for (int64_t i = 0; i < S; ++i)
      for (int64_t j = 0; j < S; ++j) {
        int inside = 0;
        for (int a = 0; a < sub; ++a)
          for (int b = 0; b < sub; ++b) {
            const double u = (double(j) + (b + 0.5) / sub) / S - 0.5 - u0;
            const double v = (double(i) + (a + 0.5) / sub) / S - 0.5 - v0;
            const double p = std::cos(theta) * u + std::sin(theta) * v,
                         q = -std::sin(theta) * u + std::cos(theta) * v;
            inside += std::abs(p) <= half_w && std::abs(q) <= half_h;
          }
        m[size_t(i * S + j)] = double(inside) / (sub * sub);
      }
    return Tensor::from_vector(m, {1, 1, S, S}, DType::F64);
  };
  const MaskMoments moments(1, S);
  auto wrapped = [](double a) { return std::atan2(std::sin(a), std::cos(a)); };
  for (double theta : {0.1, 0.3, -0.25}) {
    const std::vector<double> f = moments.forward(draw(0.08, -0.05, 0.15, 0.15, theta)).to_vector();
    EXPECT_NEAR(f[0], 4 * 0.08, 1e-3);
    EXPECT_NEAR(f[1], 4 * -0.05, 1e-3);
    EXPECT_NEAR(f[2], 0.5 * std::log((0.09 * S * S + 0.5) / double(S * S)), 2e-3);
    EXPECT_NEAR(std::hypot(f[3], f[4]), 0.0, 1e-3) << "a square has no 2nd harmonic";
    EXPECT_NEAR(wrapped(std::atan2(f[6], f[5]) - 4 * theta - M_PI), 0.0, 0.02) << "theta " << theta;
    const std::vector<double> r = moments.forward(draw(0.0, 0.0, 0.2, 0.1, theta)).to_vector();
    EXPECT_NEAR(std::atan2(r[4], r[3]), 2 * theta, 0.01) << "theta " << theta;
  }
  // An empty mask gives finite values.
  for (double x : moments.forward(Tensor::zeros({1, 1, S, S}, DType::F64)).to_vector())
    EXPECT_TRUE(std::isfinite(x));
}

TEST(WorldModelGradients, TemporalEncoderAndGoal) {
  WorldModelConfig cfg = WorldModelConfig::tiny();
  Rng rng(3);
  TemporalEncoder enc(cfg, rng);
  enc.to(DType::F64);
  randomize_norms(enc, rng);
  const int64_t B = 2, L = cfg.tokens();
  Tensor v = leaf({B, L, cfg.latent}, 4), q = leaf({B, L, cfg.q_dim}, 5), a = leaf({B, L, cfg.action_dim}, 6),
         dt = leaf({B, L, 1}, 7, 0.02, 0.1);
  EXPECT_TRUE(gradcheck([&] { return enc.forward(v, q, a, dt); }, with(enc.parameters(), {v, q, a, dt})));
  // A shorter window than h+1 uses the first positions of the table.
  Tensor v2 = leaf({B, L - 1, cfg.latent}, 8), q2 = leaf({B, L - 1, cfg.q_dim}, 9),
         a2 = leaf({B, L - 1, cfg.action_dim}, 10), dt2 = leaf({B, L - 1, 1}, 11, 0.02, 0.1);
  EXPECT_TRUE(
      gradcheck([&] { return enc.forward(v2, q2, a2, dt2); }, with(enc.parameters(), {v2, q2, a2, dt2})));
  Tensor vg = leaf({B, cfg.latent}, 12);
  EXPECT_TRUE(gradcheck([&] { return enc.encode_goal(vg); }, with(enc.parameters(), {vg})));
}

TEST(WorldModelGradients, DynamicsAndErrorHead) {
  WorldModelConfig cfg = WorldModelConfig::tiny();
  Rng rng(13);
  Dynamics dyn(cfg, rng);
  ErrorHead err(cfg, rng);
  dyn.to(DType::F64);
  err.to(DType::F64);
  const int64_t B = 3;
  Tensor z = leaf({B, cfg.latent}, 14), q = leaf({B, cfg.q_dim}, 15), dq = leaf({B, cfg.action_dim}, 16),
         dt = leaf({B, 1}, 17, 0.02, 0.1), zg = leaf({B, cfg.latent}, 18);
  EXPECT_TRUE(gradcheck([&] { return dyn.forward(z, q, dq, dt); }, with(dyn.parameters(), {z, q, dq, dt})));
  EXPECT_TRUE(gradcheck([&] { return err.forward(z, zg); }, with(err.parameters(), {z, zg})));
}

// ---------------------------------------------------------------------------------------------- structure

TEST(WorldModelStructure, GoalIsOneTokenWithZeroProprio) {
  WorldModelConfig cfg = WorldModelConfig::tiny();
  Rng rng(19);
  TemporalEncoder enc(cfg, rng);
  Tensor vg = Tensor::randn({2, cfg.latent}, rng);
  Tensor z = enc.forward(vg.unsqueeze(1), Tensor::zeros({2, 1, cfg.q_dim}),
                         Tensor::zeros({2, 1, cfg.action_dim}), Tensor::zeros({2, 1, 1}));
  EXPECT_EQ(enc.encode_goal(vg).to_vector(), z.to_vector());
}

TEST(WorldModelStructure, PaperSizeMatchesTorchParameterCount) {
  WorldModel model(WorldModelConfig{}, 0);
  // sum(p.numel() for p in torch_wmvs.WorldModel().parameters()) and its children's counts.
  EXPECT_EQ(model.num_parameters(), 7214542);
  EXPECT_EQ(model.adapter->num_parameters(), 2127818);
  EXPECT_EQ(model.encoder->num_parameters(), 4289792);
  EXPECT_EQ(model.dyn->num_parameters(), 533248);
  EXPECT_EQ(model.err->num_parameters(), 263684);

  auto buffers = model.named_buffers();
  ASSERT_EQ(buffers.size(), 11u);  // the anchor, then the encoder's and the dynamics' ProprioNorm (5 each)
  EXPECT_EQ(buffers[0].name, "adapter.anchor_proj");
  EXPECT_EQ(buffers[1].name, "encoder.proprio.q_mean");
  EXPECT_EQ(buffers[10].name, "dyn.proprio.dt_scale");
  EXPECT_EQ(buffers[0].tensor.shape(), (Shape{2112, 256}));
  EXPECT_FALSE(buffers[0].tensor.requires_grad());
  bool in_state = false, in_params = false, qkv = false;
  for (auto& nt : model.state_dict()) in_state |= nt.name == "adapter.anchor_proj";
  for (auto& nt : model.named_parameters()) {
    in_params |= nt.name == "adapter.anchor_proj";
    qkv |= nt.name == "encoder.layers.3.attn.qkv.weight" && nt.tensor.shape() == Shape{768, 256};
  }
  EXPECT_TRUE(in_state);
  EXPECT_FALSE(in_params);
  EXPECT_TRUE(qkv);
  // N(0,1)/sqrt(2112): mean square 1/2112.
  double ms = mean(square(model.adapter->anchor_proj)).item();
  EXPECT_NEAR(ms * 2112, 1.0, 0.02);
  EXPECT_EQ(model.adapter->proj->weight.shape(), (Shape{256, 8192}));
  EXPECT_EQ(model.encoder->tok->weight.shape(), (Shape{256, 271}));
  EXPECT_EQ(model.encoder->pos->weight.shape(), (Shape{1, 11, 256}));
}

TEST(WorldModelStructure, AnchorProjectionIsNotTrained) {
  WorldModelConfig cfg = WorldModelConfig::tiny();
  WorldModel model(cfg, 20);
  Rng rng(21);
  std::vector<double> anchor0 = model.adapter->anchor_proj.to_vector();
  std::vector<double> proj0 = model.adapter->proj->weight.to_vector();
  AdamW opt(model.param_refs(), AdamWOptions{1e-2});
  Tensor x = Tensor::randn({2, cfg.in_channels, cfg.image_size, cfg.image_size}, rng);
  for (int step = 0; step < 2; ++step) {
    opt.zero_grad();
    sum(square(model.adapter->forward(x))).backward();
    EXPECT_FALSE(model.adapter->anchor_proj.grad().defined());
    opt.step();
  }
  EXPECT_EQ(model.adapter->anchor_proj.to_vector(), anchor0);
  EXPECT_NE(model.adapter->proj->weight.to_vector(), proj0);
}

TEST(WorldModelStructure, SeedsAreDeterministic) {
  WorldModelConfig cfg = WorldModelConfig::tiny();
  WorldModel a(cfg, 7), b(cfg, 7), c(cfg, 8);
  auto sa = a.state_dict(), sb = b.state_dict(), sc = c.state_dict();
  ASSERT_EQ(sa.size(), sb.size());
  for (size_t i = 0; i < sa.size(); ++i) {
    EXPECT_EQ(sa[i].name, sb[i].name);
    EXPECT_EQ(sa[i].tensor.to_vector(), sb[i].tensor.to_vector()) << sa[i].name;
  }
  for (size_t i = 0; i < sa.size(); ++i) {
    const std::string& n = sa[i].name;
    bool fixed = n.find("norm") != std::string::npos || n.find(".gn") != std::string::npos ||
                 n.find(".proprio.") != std::string::npos;  // statistics, not initialization
    if (n == "adapter.anchor_proj") {                       // depends on anchor_seed only
      EXPECT_EQ(sa[i].tensor.to_vector(), sc[i].tensor.to_vector());
    } else if (!fixed) {
      EXPECT_NE(sa[i].tensor.to_vector(), sc[i].tensor.to_vector()) << n;
    }
  }
  WorldModelConfig other = cfg;
  other.anchor_seed = cfg.anchor_seed + 1;
  WorldModel d(other, 7);
  EXPECT_NE(d.adapter->anchor_proj.to_vector(), a.adapter->anchor_proj.to_vector());
  EXPECT_EQ(d.adapter->proj->weight.to_vector(), a.adapter->proj->weight.to_vector());
}

TEST(WorldModelStructure, BadInputsNameModuleAndShapes) {
  WorldModelConfig cfg = WorldModelConfig::tiny();  // latent 8, q/action 3, input (3,8,8), 3 tokens
  WorldModel m(cfg, 22);
  expect_invalid([&] { m.adapter->forward(Tensor::zeros({2, 4, 8, 8})); }, {"VisualAdapter", "(2,4,8,8)"});
  expect_invalid([&] { m.adapter->forward(Tensor::zeros({3, 8, 8})); }, {"VisualAdapter", "(3,8,8)"});
  Tensor q = Tensor::zeros({2, 3, 3}), dt = Tensor::zeros({2, 3, 1});
  expect_invalid(
      [&] {
        m.encoder->forward(Tensor::zeros({2, 4, 8}), q, q, dt);
      },
      {"TemporalEncoder", "(2,4,8)", "L <= 3"});
  expect_invalid(
      [&] {
        m.encoder->forward(Tensor::zeros({2, 3, 8}), Tensor::zeros({2, 3, 7}), q, dt);
      },
      {"TemporalEncoder", "q", "(2,3,7)", "(2,3,3)"});
  expect_invalid(
      [&] {
        m.encoder->forward(Tensor::zeros({2, 3, 8}), q, q, Tensor::zeros({2, 2, 1}));
      },
      {"TemporalEncoder", "dt", "(2,2,1)"});
  expect_invalid([&] { m.encoder->encode_goal(Tensor::zeros({2, 1, 8})); }, {"encode_goal", "(2,1,8)"});
  Tensor z = Tensor::zeros({2, 8}), q2 = Tensor::zeros({2, 3});
  expect_invalid(
      [&] {
        m.dyn->forward(Tensor::zeros({2, 9}), q2, q2, Tensor::zeros({2, 1}));
      },
      {"Dynamics", "(2,9)"});
  expect_invalid([&] { m.dyn->forward(z, q2, q2, Tensor::zeros({2, 2})); }, {"Dynamics", "dt", "(2,2)"});
  expect_invalid([&] { m.err->forward(z, Tensor::zeros({3, 8})); }, {"ErrorHead", "(2,8)", "(3,8)"});
}

// ---------------------------------------------------------------------------------------------- torch

namespace {
// Worst |a - b| relative to |b| (floored at 1e-6 so that near-zero entries compare absolutely).
double worst_rel(const Tensor& a, const Tensor& b) {
  std::vector<double> x = a.to_vector(), y = b.to_vector();
  double worst = 0;
  for (size_t i = 0; i < x.size(); ++i)
    worst = std::max(worst, std::abs(x[i] - y[i]) / (1e-6 + std::abs(y[i])));
  return worst;
}
// Worst |a - b| relative to the largest |b|: for gradients, whose tiny entries carry cancellation noise.
double worst_scaled(const Tensor& a, const Tensor& b) {
  std::vector<double> x = a.to_vector(), y = b.to_vector();
  double worst = 0, scale = 1e-300;
  for (size_t i = 0; i < x.size(); ++i)
    worst = std::max(worst, std::abs(x[i] - y[i])), scale = std::max(scale, std::abs(y[i]));
  return worst / scale;
}
}  // namespace

TEST(WorldModelTorch, MatchesReferenceInFloat64) {
  const std::string ref_model = std::string(WMVS_SOURCE_DIR) + "/../shared/anchors/torch_wmvs.py";
  if (!std::filesystem::exists(ref_model))
    GTEST_SKIP() << "reference model " << ref_model << " is missing (it lives outside the repository)";
  if (!torch_available()) GTEST_SKIP() << "python3-torch is not installed for /usr/bin/python3";

  WorldModelConfig cfg;  // paper sizes: the reference classes are hard-wired to them
  WorldModel model(cfg, 23);
  model.to(DType::F64);
  Rng rng(24);
  randomize_norms(model, rng);
  const int64_t B = 2, T = cfg.tokens(), D = cfg.latent, S = cfg.image_size;
  auto r = [&](const Shape& s) { return Tensor::randn(s, rng, DType::F64); };
  // B·T history frames, then B goal frames, through the adapter in one batch (as stage1_loss).
  Tensor frames = r({B * T + B, cfg.in_channels, S, S}).set_requires_grad();
  Tensor q = r({B, T, cfg.q_dim}), a_prev = r({B, T, cfg.action_dim});
  Tensor dt = Tensor::uniform({B, T, 1}, rng, 0.02, 0.1, DType::F64);
  Tensor q_t = r({B, cfg.q_dim}), dq_dt = r({B, cfg.action_dim});
  Tensor dt_t = Tensor::uniform({B, 1}, rng, 0.02, 0.1, DType::F64);
  Tensor probe_z = r({B, D}), probe_g = r({B, D}), probe_e = r({B, cfg.error_dim}),
         probe_n = r({B, cfg.error_dim});

  auto dir = std::filesystem::temp_directory_path();
  std::string in = (dir / "wmvs_world_model_in.safetensors").string(),
              out = (dir / "wmvs_world_model_out.safetensors").string();
  std::vector<NamedTensor> file;
  for (auto& nt : model.state_dict()) file.push_back({"param." + nt.name, nt.tensor});
  for (auto& [n, t] : std::vector<std::pair<std::string, Tensor>>{{"frames", frames},
                                                                  {"q", q},
                                                                  {"a_prev", a_prev},
                                                                  {"dt", dt},
                                                                  {"q_t", q_t},
                                                                  {"dq_dt", dq_dt},
                                                                  {"dt_t", dt_t},
                                                                  {"probe_z", probe_z},
                                                                  {"probe_g", probe_g},
                                                                  {"probe_e", probe_e},
                                                                  {"probe_n", probe_n}})
    file.push_back({"in." + n, t.detach()});
  save_safetensors(in, file);
  std::string cmd = std::string("cd ") + WMVS_SOURCE_DIR +
                    "/tests/torch_reference && /usr/bin/python3 world_model_ref.py " + ref_model + " " + in +
                    " " + out;
  ASSERT_EQ(std::system(cmd.c_str()), 0) << cmd;
  SafetensorsFile ref = load_safetensors(out);

  Tensor v_all = model.adapter->forward(frames);  // (B·T+B, D)
  Tensor v = v_all.narrow(0, 0, B * T).reshape({B, T, D}), v_g = v_all.narrow(0, B * T, B);
  Tensor z = model.encoder->forward(v, q, a_prev, dt);                              // (B,D)
  Tensor z_g = model.encoder->encode_goal(v_g);                                     // (B,D)
  Tensor z_next = model.dyn->forward(z, q_t, dq_dt, dt_t);                          // (B,D)
  Tensor e = model.err->forward(z, z_g), e_next = model.err->forward(z_next, z_g);  // (B,4)
  Tensor loss = add(add(sum(mul(z, probe_z)), sum(mul(z_g, probe_g))),
                    add(sum(mul(e, probe_e)), sum(mul(e_next, probe_n))));
  loss.backward();

  for (auto& [name, t] : std::vector<std::pair<std::string, Tensor>>{
           {"v_all", v_all}, {"z", z}, {"z_g", z_g}, {"z_next", z_next}, {"e", e}, {"e_next", e_next}}) {
    ASSERT_EQ(t.shape(), ref.get(name).shape()) << name;
    EXPECT_LT(worst_rel(t, ref.get(name)), 1e-9) << name;
  }
  int compared = 0;
  for (auto& nt : model.named_parameters()) {
    ASSERT_TRUE(ref.has("grad." + nt.name)) << nt.name;
    ASSERT_TRUE(nt.tensor.grad().defined()) << nt.name;
    EXPECT_LT(worst_scaled(nt.tensor.grad(), ref.get("grad." + nt.name)), 1e-9) << "gradient of " << nt.name;
    ++compared;
  }
  EXPECT_EQ(compared, int(model.named_parameters().size()));
  std::filesystem::remove(in);
  std::filesystem::remove(out);
}
