#include <gtest/gtest.h>
#include <omp.h>
#include <unistd.h>

#include <cmath>
#include <cstring>
#include <filesystem>
#include <functional>
#include <limits>
#include <numbers>

#include "core/lr_schedule.h"
#include "core/ops/elementwise.h"
#include "core/optim.h"
#include "core/safetensors.h"

using namespace wm;

namespace {

Tensor param(const std::vector<double>& v, DType dt = DType::F64) {
  Tensor p = Tensor::from_vector(v, Shape{int64_t(v.size())}, dt);
  p.set_requires_grad();
  return p;
}

void set_grad(Tensor& p, const std::vector<double>& g) {
  p.set_grad(Tensor::from_vector(g, p.shape(), p.dtype()));
}

void expect_values(const Tensor& t, const std::vector<double>& expected, double tol) {
  std::vector<double> v = t.to_vector();
  ASSERT_EQ(v.size(), expected.size());
  for (size_t i = 0; i < v.size(); ++i) EXPECT_NEAR(v[i], expected[i], tol) << "element " << i;
}

std::string error_of(const std::function<void()>& f) {
  try {
    f();
  } catch (const std::exception& e) {
    return e.what();
  }
  return "<no exception>";
}

}  // namespace

// ---------------------------------------------------------------------------------------------- SGD

TEST(SGD, MomentumTwoStepsByHand) {
  for (DType dt : {DType::F64, DType::F32}) {
    const double tol = dt == DType::F64 ? 1e-15 : 1e-6;
    Tensor p = param({1.0, -2.0}, dt);
    SGD opt({{"p", p}}, {.lr = 0.1, .momentum = 0.9});
    // Step 1: buf = g1 = (0.5, -1.0) (first update: no dampening); p = (1 - 0.1*0.5, -2 + 0.1*1.0) = (0.95,
    // -1.9).
    set_grad(p, {0.5, -1.0});
    opt.step();
    expect_values(p, {0.95, -1.9}, tol);
    // Step 2: buf = 0.9*(0.5, -1.0) + (0.2, 0.4) = (0.65, -0.5); p = (0.95 - 0.065, -1.9 + 0.05) = (0.885,
    // -1.85).
    set_grad(p, {0.2, 0.4});
    opt.step();
    expect_values(p, {0.885, -1.85}, tol);
    EXPECT_EQ(opt.step_count(), 2);
  }
}

TEST(SGD, NesterovWithWeightDecayByHand) {
  Tensor p = param({1.0});
  SGD opt({{"p", p}}, {.lr = 0.1, .momentum = 0.9, .weight_decay = 0.1, .nesterov = true});
  // Step 1: d = 0.5 + 0.1*1 = 0.6; buf = 0.6; d = 0.6 + 0.9*0.6 = 1.14; p = 1 - 0.1*1.14 = 0.886.
  set_grad(p, {0.5});
  opt.step();
  expect_values(p, {0.886}, 1e-15);
  // Step 2: d = 0.2 + 0.1*0.886 = 0.2886; buf = 0.9*0.6 + 0.2886 = 0.8286; d = 0.2886 + 0.9*0.8286 = 1.03434;
  //         p = 0.886 - 0.103434 = 0.782566.
  set_grad(p, {0.2});
  opt.step();
  expect_values(p, {0.782566}, 1e-15);
}

TEST(SGD, DampeningAndPlainWeightDecayByHand) {
  Tensor p = param({1.0});
  SGD opt({{"p", p}}, {.lr = 0.1, .momentum = 0.9, .dampening = 0.5});
  // Step 1: buf = 0.5 (dampening is not applied on the first update); p = 1 - 0.05 = 0.95.
  set_grad(p, {0.5});
  opt.step();
  expect_values(p, {0.95}, 1e-15);
  // Step 2: buf = 0.9*0.5 + (1 - 0.5)*0.2 = 0.55; p = 0.95 - 0.055 = 0.895.
  set_grad(p, {0.2});
  opt.step();
  expect_values(p, {0.895}, 1e-15);

  Tensor q = param({2.0});
  SGD plain({{"q", q}}, {.lr = 0.1, .weight_decay = 0.5});
  // Step 1: d = 1 + 0.5*2 = 2; q = 2 - 0.2 = 1.8.  Step 2: d = 1 + 0.5*1.8 = 1.9; q = 1.8 - 0.19 = 1.61.
  set_grad(q, {1.0});
  plain.step();
  expect_values(q, {1.8}, 1e-15);
  plain.step();
  expect_values(q, {1.61}, 1e-15);
  // Without momentum there are no buffers, only step counts.
  std::vector<NamedTensor> st = plain.state();
  ASSERT_EQ(st.size(), 2u);
  EXPECT_EQ(st[1].name, "q.step");
}

TEST(SGD, RejectsBadOptions) {
  Tensor p = param({1.0});
  EXPECT_THROW(SGD({{"p", p}}, {.lr = 0.1, .nesterov = true}), std::invalid_argument);
  EXPECT_THROW(SGD({{"p", p}}, {.lr = -1}), std::invalid_argument);
  EXPECT_THROW(SGD({}, {.lr = 0.1}), std::invalid_argument);
  EXPECT_THROW(SGD({{"p", p}, {"p", param({2.0})}}, {.lr = 0.1}), std::invalid_argument);
  EXPECT_THROW(SGD({{"p", p}, {"q", p}}, {.lr = 0.1}), std::invalid_argument);
  Tensor m = Tensor::zeros({2, 3}).set_requires_grad();
  std::string msg = error_of([&] { SGD({{"mt", m.transpose(0, 1)}}, {.lr = 0.1}); });
  EXPECT_NE(msg.find("'mt'"), std::string::npos) << msg;
}

// ---------------------------------------------------------------------------------------------- Adam

// Shared by the Adam tests: p0 = (1, 2), g1 = (0.5, -1), g2 = (0.1, 0.2), lr 0.1, betas (0.9, 0.999), eps
// 1e-8.
TEST(Adam, TwoStepsByHand) {
  for (DType dt : {DType::F64, DType::F32}) {
    const double tol = dt == DType::F64 ? 1e-14 : 2e-6;
    Tensor p = param({1.0, 2.0}, dt);
    Adam opt({{"p", p}}, {.lr = 0.1});
    // Step 1: m = 0.1*g1 = (0.05, -0.1); v = 0.001*g1^2 = (0.00025, 0.001); bc1 = 0.1, bc2 = 0.001;
    //   step_size = 0.1/0.1 = 1; denom = sqrt(v)/sqrt(0.001) + 1e-8 = (0.5 + 1e-8, 1 + 1e-8);
    //   p = (1 - 0.05/0.50000001, 2 + 0.1/1.00000001) = (0.900000002, 2.099999999).
    set_grad(p, {0.5, -1.0});
    opt.step();
    expect_values(p, {0.900000002, 2.099999999}, tol);
    // Step 2: m = 0.9*(0.05, -0.1) + 0.1*(0.1, 0.2) = (0.055, -0.07);
    //   v = 0.999*(0.00025, 0.001) + 0.001*(0.01, 0.04) = (0.00025975, 0.001039);
    //   bc1 = 1 - 0.81 = 0.19, bc2 = 1 - 0.998001 = 0.001999; step_size = 0.1/0.19;
    //   p = p1 - (0.1/0.19) * m / (sqrt(v)/sqrt(0.001999) + 1e-8) = (0.8196959063846517, 2.1511026060095055).
    set_grad(p, {0.1, 0.2});
    opt.step();
    const double d0 = std::sqrt(0.00025975) / std::sqrt(0.001999) + 1e-8;
    const double d1 = std::sqrt(0.001039) / std::sqrt(0.001999) + 1e-8;
    expect_values(p, {0.900000002 - 0.1 / 0.19 * 0.055 / d0, 2.099999999 + 0.1 / 0.19 * 0.07 / d1}, tol);
    expect_values(p, {0.8196959063846517, 2.1511026060095055}, tol);
  }
}

TEST(Adam, L2WeightDecayByHand) {
  Tensor p = param({1.0, 2.0});
  Adam opt({{"p", p}}, {.lr = 0.1, .weight_decay = 0.1});
  // Step 1: g = g1 + 0.1*p0 = (0.6, -0.8); m = (0.06, -0.08); v = (0.00036, 0.00064);
  //   p = (1 - 0.06/(0.6 + 1e-8), 2 + 0.08/(0.8 + 1e-8)) = (0.9000000016666666, 2.09999999875).
  set_grad(p, {0.5, -1.0});
  opt.step();
  expect_values(p, {1 - 0.06 / (0.6 + 1e-8), 2 + 0.08 / (0.8 + 1e-8)}, 1e-14);
  // Step 2: g = (0.1 + 0.1*0.9000000016666666, 0.2 + 0.1*2.09999999875) = (0.19000000016666666,
  // 0.409999999875);
  //   m = 0.9*m1 + 0.1*g, v = 0.999*v1 + 0.001*g^2; p = p1 - (0.1/0.19) * m / (sqrt(v)/sqrt(0.001999) + 1e-8)
  //     = (0.8136483454297575, 2.1256716600706453).
  set_grad(p, {0.1, 0.2});
  opt.step();
  const double g0 = 0.1 + 0.1 * 0.9000000016666666, g1 = 0.2 + 0.1 * 2.09999999875;
  const double m0 = 0.9 * 0.06 + 0.1 * g0, m1 = 0.9 * -0.08 + 0.1 * g1;
  const double v0 = 0.999 * 0.00036 + 0.001 * g0 * g0, v1 = 0.999 * 0.00064 + 0.001 * g1 * g1;
  expect_values(p,
                {0.9000000016666666 - 0.1 / 0.19 * m0 / (std::sqrt(v0) / std::sqrt(0.001999) + 1e-8),
                 2.09999999875 - 0.1 / 0.19 * m1 / (std::sqrt(v1) / std::sqrt(0.001999) + 1e-8)},
                1e-14);
  expect_values(p, {0.8136483454297575, 2.1256716600706453}, 1e-14);
}

TEST(AdamW, DecoupledWeightDecayByHand) {
  for (DType dt : {DType::F64, DType::F32}) {
    const double tol = dt == DType::F64 ? 1e-14 : 2e-6;
    Tensor p = param({1.0, 2.0}, dt);
    AdamW opt({{"p", p}}, {.lr = 0.1, .weight_decay = 0.1});
    // Step 1: p *= 1 - 0.1*0.1 = 0.99 -> (0.99, 1.98); the moments see the raw gradient, as in plain Adam:
    //   p = (0.99 - 0.05/0.50000001, 1.98 + 0.1/1.00000001) = (0.890000002, 2.079999999).
    set_grad(p, {0.5, -1.0});
    opt.step();
    expect_values(p, {0.890000002, 2.079999999}, tol);
    // Step 2: p = 0.99*p1 - (0.1/0.19) * m / denom with m, denom from plain Adam's step 2
    //   = (0.8811000019800001 - 0.0809..., 2.05919999901 + 0.0591...) =
    //   (0.8007959063646517, 2.1103026060195056).
    set_grad(p, {0.1, 0.2});
    opt.step();
    const double d0 = std::sqrt(0.00025975) / std::sqrt(0.001999) + 1e-8;
    const double d1 = std::sqrt(0.001039) / std::sqrt(0.001999) + 1e-8;
    expect_values(
        p, {0.99 * 0.890000002 - 0.1 / 0.19 * 0.055 / d0, 0.99 * 2.079999999 + 0.1 / 0.19 * 0.07 / d1}, tol);
    expect_values(p, {0.8007959063646517, 2.1103026060195056}, tol);
  }
  Tensor p = param({1.0});
  EXPECT_EQ(AdamW({{"p", p}}, {}).options().weight_decay, 1e-2);  // PyTorch's default
  EXPECT_THROW(AdamW({{"p", p}}, {.beta1 = 1.0}), std::invalid_argument);
}

TEST(Adam, SkipsParametersWithoutGradient) {
  Tensor a = param({1.0, 2.0}), b = param({3.0});
  Adam opt({{"a", a}, {"b", b}}, {.lr = 0.1});
  set_grad(a, {0.5, -1.0});
  opt.step();
  EXPECT_EQ(b.to_vector(), std::vector<double>{3.0});
  std::vector<NamedTensor> st = opt.state();
  ASSERT_EQ(st.size(), 4u);  // step, a.step, a.exp_avg, a.exp_avg_sq: b has no state
  EXPECT_EQ(st[0].name, "step");
  EXPECT_EQ(st[1].name, "a.step");
  EXPECT_EQ(st[2].name, "a.exp_avg");
  EXPECT_EQ(st[3].name, "a.exp_avg_sq");
  // b's first update uses its own step count t = 1, not the optimizer's 2: m = 0.1*2 = 0.2, v = 0.001*4 =
  // 0.004, step_size = 0.1/(1 - 0.9) = 1, b = 3 - 0.2/(sqrt(0.004)/sqrt(0.001) + 1e-8) = 3 - 0.2/(2 + 1e-8)
  // = 2.900000000499...
  set_grad(b, {2.0});
  opt.step();
  expect_values(b, {3.0 - 0.2 / (2.0 + 1e-8)}, 1e-14);
  EXPECT_EQ(opt.state().size(), 7u);  // step + 3 each for a and b
}

// ---------------------------------------------------------------------------------------------- zero_grad

TEST(Optimizer, ZeroGradReleasesGradientsByDefault) {
  Tensor a = param({1.0, 2.0}, DType::F32);
  set_grad(a, {5.0, 6.0});
  SGD opt({{"a", a}}, {.lr = 0.1});
  opt.zero_grad();
  EXPECT_FALSE(a.grad().defined());
  opt.step();  // no gradient: the parameter is skipped
  EXPECT_EQ(a.to_vector(), (std::vector<double>{1.0, 2.0}));
}

TEST(Optimizer, ZeroGradKeepsBuffers) {
  Tensor a = param({1.0, 2.0}, DType::F32), b = param({3.0}, DType::F32);
  set_grad(a, {5.0, 6.0});
  const void* storage = a.grad().raw_data();
  SGD opt({{"a", a}, {"b", b}}, {.lr = 0.1});
  opt.zero_grad(/*set_to_none=*/false);
  EXPECT_EQ(a.grad().to_vector(), (std::vector<double>{0.0, 0.0}));
  EXPECT_EQ(a.grad().raw_data(), storage);
  EXPECT_FALSE(b.grad().defined());
  opt.step();  // zero gradients: no change
  EXPECT_EQ(a.to_vector(), (std::vector<double>{1.0, 2.0}));
}

// ---------------------------------------------------------------------------------------------- clipping

TEST(ClipGradNorm, NormAndScaling) {
  Tensor a = param({3.0, 4.0}), b = param({12.0}), c = param({7.0});
  set_grad(a, {3.0, 4.0});
  set_grad(b, {12.0});
  std::vector<ParamRef> ps = {{"a", a}, {"b", b}, {"c", c}};  // c has no grad: skipped
  // Below the threshold: sqrt(9 + 16 + 144) = 13, grads untouched.
  EXPECT_DOUBLE_EQ(clip_grad_norm(ps, 20.0), 13.0);
  EXPECT_EQ(b.grad().to_vector(), std::vector<double>{12.0});
  // Above: scaled by 6.5 / (13 + 1e-6) so the new norm is ~6.5.
  EXPECT_DOUBLE_EQ(clip_grad_norm(ps, 6.5), 13.0);
  const double k = 6.5 / (13.0 + 1e-6);
  expect_values(a.grad(), {3.0 * k, 4.0 * k}, 1e-15);
  expect_values(b.grad(), {12.0 * k}, 1e-15);
  EXPECT_NEAR(clip_grad_norm(ps, 100.0), 6.5, 1e-6);
  EXPECT_FALSE(c.grad().defined());
}

TEST(ClipGradNorm, NonFiniteIsReportedNotApplied) {
  Tensor a = param({1.0}), b = param({1.0, 1.0}, DType::F32);
  set_grad(a, {1.0});
  set_grad(b, {std::numeric_limits<double>::quiet_NaN(), 2.0});
  std::vector<ParamRef> ps = {{"a", a}, {"enc.b", b}};
  EXPECT_TRUE(std::isnan(clip_grad_norm(ps, 1.0)));
  EXPECT_EQ(a.grad().to_vector(), std::vector<double>{1.0});  // untouched
  std::string msg = error_of([&] { clip_grad_norm(ps, 1.0, true); });
  EXPECT_NE(msg.find("'enc.b'"), std::string::npos) << msg;
  set_grad(b, {std::numeric_limits<double>::infinity(), 2.0});
  EXPECT_TRUE(std::isinf(clip_grad_norm(ps, 1.0)));
}

TEST(ClipGradNorm, IndependentOfThreadCount) {
  Rng rng(7);
  Tensor p = Tensor::zeros({300001}).set_requires_grad();
  p.set_grad(Tensor::randn({300001}, rng));
  std::vector<ParamRef> ps = {{"p", p}};
  const int threads = omp_get_max_threads();
  omp_set_num_threads(1);
  double one = clip_grad_norm(ps, 1e9);
  omp_set_num_threads(std::max(2, threads));
  double many = clip_grad_norm(ps, 1e9);
  omp_set_num_threads(threads);
  EXPECT_EQ(std::memcmp(&one, &many, sizeof(double)), 0);
  double ref = 0;
  for (double v : p.grad().to_vector()) ref += v * v;
  EXPECT_NEAR(one, std::sqrt(ref), 1e-9 * std::sqrt(ref));
}

// ---------------------------------------------------------------------------------------------- schedule

TEST(WarmupCosineSchedule, KeySteps) {
  WarmupCosineSchedule s(1.0, 10, 110, 0.1);
  EXPECT_DOUBLE_EQ(s.lr_at(0), 0.1);    // 1.0 * (0 + 1) / 10
  EXPECT_DOUBLE_EQ(s.lr_at(4), 0.5);    // 1.0 * 5 / 10
  EXPECT_DOUBLE_EQ(s.lr_at(9), 1.0);    // warm-up end: 10 / 10
  EXPECT_DOUBLE_EQ(s.lr_at(10), 1.0);   // cosine start: progress 0
  EXPECT_DOUBLE_EQ(s.lr_at(60), 0.55);  // progress 0.5: 0.1 + 0.9 * (1 + cos(pi/2)) / 2
  EXPECT_NEAR(s.lr_at(35), 0.1 + 0.9 * 0.5 * (1 + std::cos(std::numbers::pi * 0.25)), 1e-15);
  EXPECT_NEAR(s.lr_at(109), 0.1 + 0.9 * 0.5 * (1 + std::cos(std::numbers::pi * 0.99)), 1e-15);
  EXPECT_DOUBLE_EQ(s.lr_at(110), 0.1);     // end
  EXPECT_DOUBLE_EQ(s.lr_at(100000), 0.1);  // past end
  WarmupCosineSchedule no_warmup(2.0, 0, 4);
  EXPECT_DOUBLE_EQ(no_warmup.lr_at(0), 2.0);
  EXPECT_DOUBLE_EQ(no_warmup.lr_at(2), 1.0);
  EXPECT_DOUBLE_EQ(no_warmup.lr_at(4), 0.0);
  EXPECT_THROW(s.lr_at(-1), std::invalid_argument);
  EXPECT_THROW(WarmupCosineSchedule(1.0, 20, 10), std::invalid_argument);
  EXPECT_THROW(WarmupCosineSchedule(1.0, 0, 10, 2.0), std::invalid_argument);
}

// ---------------------------------------------------------------------------------------------- state

namespace {

struct Model {
  Tensor w, b, unused;
  explicit Model(uint64_t seed) {
    Rng rng(seed);
    w = Tensor::randn({33, 17}, rng).set_requires_grad();
    b = Tensor::randn({17}, rng).set_requires_grad();
    unused = Tensor::randn({5}, rng).set_requires_grad();
  }
  Model clone() const {
    Model m(0);
    m.w.copy_(w), m.b.copy_(b), m.unused.copy_(unused);
    return m;
  }
  std::vector<ParamRef> params() { return {{"enc.w", w}, {"enc.b", b}, {"head.unused", unused}}; }
  void set_grads(uint64_t seed) {
    Rng rng(seed);
    w.set_grad(Tensor::randn(w.shape(), rng));
    b.set_grad(Tensor::randn(b.shape(), rng));
  }
};

bool bitwise_equal(const Tensor& a, const Tensor& b) {
  return a.shape() == b.shape() && a.dtype() == b.dtype() &&
         std::memcmp(a.raw_data(), b.raw_data(), a.numel() * dtype_size(a.dtype())) == 0;
}

template <class Opt, class Options>
void check_resume(const Options& options) {
  Model m(1);
  Opt opt(m.params(), options);
  for (uint64_t s = 0; s < 3; ++s) {
    m.set_grads(100 + s);
    opt.step();
  }
  // Through a safetensors file, as a checkpoint would.
  std::string path = "/tmp/wm_test_optim_state_" + std::to_string(::getpid()) + ".safetensors";
  save_safetensors(path, opt.state());
  SafetensorsFile f = load_safetensors(path);
  std::filesystem::remove(path);

  Model r = m.clone();
  Opt resumed(r.params(), options);
  resumed.load_state(f.tensors);
  EXPECT_EQ(resumed.step_count(), 3);
  m.set_grads(200);
  r.set_grads(200);
  opt.step();
  resumed.step();
  EXPECT_TRUE(bitwise_equal(m.w, r.w));
  EXPECT_TRUE(bitwise_equal(m.b, r.b));
  EXPECT_TRUE(bitwise_equal(m.unused, r.unused));
}

}  // namespace

TEST(OptimizerState, ResumeGivesIdenticalNextStep) {
  check_resume<Adam>(AdamOptions{.lr = 1e-2, .weight_decay = 1e-3});
  check_resume<AdamW>(AdamWOptions{.lr = 1e-2});
  check_resume<SGD>(SGDOptions{.lr = 1e-2, .momentum = 0.9, .nesterov = true});
}

TEST(OptimizerState, LoadStateNamesTheBadKey) {
  Model m(1);
  Adam opt(m.params(), {.lr = 1e-2});
  m.set_grads(5);
  opt.step();
  std::vector<NamedTensor> st = opt.state();

  Model r(2);
  Adam fresh(r.params(), {.lr = 1e-2});
  auto load_modified = [&](auto edit) {
    std::vector<NamedTensor> s = st;
    edit(s);
    return error_of([&] { fresh.load_state(s); });
  };
  std::string msg = load_modified([](auto& s) { s[2].name = "enc.w.exp_avgg"; });
  EXPECT_NE(msg.find("unexpected keys 'enc.w.exp_avgg'"), std::string::npos) << msg;
  EXPECT_NE(msg.find("'enc.w' has partial state, missing 'enc.w.exp_avg'"), std::string::npos) << msg;
  msg = load_modified([](auto& s) {
    for (auto& nt : s)
      if (nt.name == "enc.b.exp_avg_sq") nt.tensor = Tensor::zeros({16});
  });
  EXPECT_NE(msg.find("'enc.b.exp_avg_sq' has shape (16,), expected (17,)"), std::string::npos) << msg;
  msg = load_modified([](auto& s) { s.erase(s.begin()); });
  EXPECT_NE(msg.find("missing key 'step'"), std::string::npos) << msg;
  msg = load_modified([](auto& s) { s[1].tensor = Tensor::scalar(1.5, DType::F64); });
  EXPECT_NE(msg.find("'enc.w.step'"), std::string::npos) << msg;
  // A failed load changes nothing.
  EXPECT_EQ(fresh.step_count(), 0);
  EXPECT_EQ(fresh.state().size(), 1u);
  // The unmodified state loads.
  fresh.load_state(st);
  EXPECT_EQ(fresh.step_count(), 1);
  EXPECT_EQ(fresh.state().size(), st.size());
}

TEST(Adam, Float32MatchesFloat64AndIgnoresThreadCount) {
  // 100003 elements: above the parallel grain and not a multiple of the vector width, so the chunked
  // vector path and its masked tail are both exercised.
  const int64_t n = 100003;
  Rng rng(9);
  Tensor init = Tensor::randn({n}, rng, DType::F64);
  std::vector<Tensor> grads;
  for (int s = 0; s < 3; ++s) grads.push_back(Tensor::randn({n}, rng, DType::F64));
  auto run = [&](DType dt, int threads) {
    Tensor p = init.to(dt).clone().set_requires_grad();
    AdamW opt({{"p", p}}, {.lr = 1e-2, .weight_decay = 0.1});
    const int saved = omp_get_max_threads();
    omp_set_num_threads(threads);
    for (const Tensor& g : grads) {
      p.set_grad(g.to(dt));
      opt.step();
    }
    omp_set_num_threads(saved);
    return p;
  };
  Tensor one = run(DType::F32, 1), two = run(DType::F32, 2), ref = run(DType::F64, 2);
  EXPECT_EQ(std::memcmp(one.raw_data(), two.raw_data(), n * sizeof(float)), 0);
  std::vector<double> a = one.to_vector(), r = ref.to_vector();
  double worst = 0;
  for (int64_t i = 0; i < n; ++i) worst = std::max(worst, std::abs(a[i] - r[i]));
  EXPECT_LT(worst, 1e-5);
}

TEST(AdamW, ManyParametersInOneStepEqualEachOnItsOwn) {
  // The step splits the elements of all parameters, end to end, over the threads: chunks start and end
  // inside tensors, and a tensor may be shared by both threads. Every parameter must come out exactly as if
  // it were the only one, in float32 and float64 alike, with the skipped (gradient-less) one untouched.
  const std::vector<int64_t> sizes = {5, 40000, 3, 70001, 17, 1};
  Rng rng(21);
  std::vector<Tensor> init, grads;
  for (size_t i = 0; i < sizes.size(); ++i) {
    const DType dt = i % 3 == 1 ? DType::F64 : DType::F32;
    init.push_back(Tensor::randn({sizes[i]}, rng, dt));
    grads.push_back(Tensor::randn({sizes[i]}, rng, dt));
  }
  const AdamWOptions o{.lr = 1e-2, .weight_decay = 0.1};
  const int saved = omp_get_max_threads();
  omp_set_num_threads(2);
  std::vector<Tensor> together;
  std::vector<ParamRef> refs;
  for (size_t i = 0; i < sizes.size(); ++i) {
    together.push_back(init[i].clone().set_requires_grad());
    std::string name = "p";  // (not "p" + to_string: GCC 12 warns falsely on that)
    name += std::to_string(i);
    refs.push_back({name, together.back()});
  }
  AdamW all(refs, o);
  for (int s = 0; s < 2; ++s) {
    for (size_t i = 0; i < sizes.size(); ++i)
      if (i != 2) together[i].set_grad(grads[i] * double(s + 1));
    all.step();
  }
  for (size_t i = 0; i < sizes.size(); ++i) {
    Tensor alone = init[i].clone().set_requires_grad();
    AdamW one({{"p", alone}}, o);
    for (int s = 0; s < 2 && i != 2; ++s) {
      alone.set_grad(grads[i] * double(s + 1));
      one.step();
    }
    const size_t bytes = size_t(sizes[i]) * dtype_size(alone.dtype());
    EXPECT_EQ(std::memcmp(alone.raw_data(), together[i].raw_data(), bytes), 0) << "parameter " << i;
  }
  omp_set_num_threads(saved);
}

TEST(AdamW, StridedGradientsOfSeveralParametersStayValidUntilTheUpdate) {
  // Hand-set strided gradients are made contiguous for the step; each copy must live until the update
  // that reads it, even while the next parameter's copy is being made.
  Rng rng(5);
  const std::vector<int64_t> rows = {300, 300, 300};
  std::vector<Tensor> init, grads_t;
  for (int64_t r : rows) {
    init.push_back(Tensor::randn({r, 200}, rng));
    grads_t.push_back(Tensor::randn({200, r}, rng));  // its transpose is the (r,200) gradient, strided
  }
  const AdamWOptions o{.lr = 1e-2, .weight_decay = 0.1};
  auto run = [&](bool strided) {
    std::vector<Tensor> ps;
    std::vector<ParamRef> refs;
    for (size_t i = 0; i < rows.size(); ++i) {
      ps.push_back(init[i].clone().set_requires_grad());
      std::string name = "p";
      name += std::to_string(i);
      refs.push_back({name, ps.back()});
    }
    AdamW opt(refs, o);
    for (size_t i = 0; i < rows.size(); ++i) {
      Tensor g = grads_t[i].transpose(0, 1);
      ps[i].set_grad(strided ? g : g.contiguous());
    }
    opt.step();
    return ps;
  };
  std::vector<Tensor> a = run(true), b = run(false);
  for (size_t i = 0; i < rows.size(); ++i) {
    EXPECT_TRUE(a[i].is_contiguous());
    EXPECT_EQ(std::memcmp(a[i].raw_data(), b[i].raw_data(), size_t(a[i].numel()) * sizeof(float)), 0)
        << "parameter " << i;
  }
}
