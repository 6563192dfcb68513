// Stage 1 end to end on the tiny simulated preset: windows and batches, the loss and its gradient in
// float64, what may enter a batch, determinism, exact resume after a kill, evaluation, refusals.
#include <H5Cpp.h>
#include <gtest/gtest.h>

#include <atomic>
#include <cmath>
#include <filesystem>
#include <fstream>

#include "cli_util.h"
#include "core/ops/loss.h"
#include "core/ops/reduce.h"
#include "core/safetensors.h"
#include "data/labeler.h"
#include "gradcheck.h"
#include "stage_fixture.h"
#include "train/collect.h"
#include "train/proprio_stats.h"
#include "train/stage1.h"
#include "train/stage1_eval.h"

using namespace wm;
using namespace wm::train;
namespace fs = std::filesystem;

namespace {

fs::path dir() {
  static const fs::path d = wm::testing::scratch_dir("wmvs_test_stage1");
  return d;
}

// A run directory of this test, emptied first.
std::string fresh(const std::string& name) {
  fs::remove_all(dir() / name);
  return (dir() / name).string();
}

std::string cli(const std::string& args, int* code, const std::string& env = "") {
  return wm::testing::run_cli(args, code, (dir() / "cli_output.txt").string(), env);
}

// The tiny dataset (stage_fixture.h), built once per executable build and kept on disk.
const std::string& features_path() {
  static const std::string p = wm::testing::tiny_feature_file(dir());
  return p;
}

// A Stage 1 config with tiny sizes; `patch` edits it before it is written.
std::string write_config(const std::string& name, const std::function<void(nlohmann::json&)>& patch = {}) {
  nlohmann::json c = {{"stage", 1},
                      {"out", (dir() / ("run_" + name)).string()},
                      {"data", {{"features", features_path()}, {"backbone", "oriented_gradients"}}},
                      {"model",
                       {{"latent", 16},
                        {"layers", 1},
                        {"heads", 2},
                        {"ff", 32},
                        {"history", 10},
                        {"adapter_widths", {8, 16}},
                        {"groups", 4},
                        {"dynamics_hidden", 32},
                        {"error_hidden", 16}}},
                      {"loss", {{"lambda_e", 1.0}, {"lambda_f", 0.5}}},
                      {"optim", {{"lr", 3e-3}, {"warmup_steps", 2}, {"min_lr", 1e-5}}},
                      {"train",
                       {{"batch", 16},
                        {"windows_per_run", 4},
                        {"max_epochs", 3},
                        {"patience", 5},
                        {"checkpoint_every_steps", 3},
                        {"seed", 5},
                        {"hindsight_goals", 0.5}}}};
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
  ConfigReader r = ConfigReader::from_string(
      R"({"latent": 16, "layers": 1, "heads": 2, "ff": 32, "adapter_widths": [8, 16], "groups": 4,
          "dynamics_hidden": 32, "error_hidden": 16})",
      "test");
  return read_world_model_config(r);
}

using wm::testing::expect_same_tensors;

}  // namespace

TEST(Stage1Windows, TokensRepeatFrameZeroBeforeTheStartAndCarryTheActions) {
  const TrajectorySet& set = train_set();
  ASSERT_FALSE(set.trajectories.empty());
  const ModelData& d = set.trajectories[0];
  ASSERT_GE(d.frames, 4);
  const int h = 10;
  const WindowBatch b = make_batch(set, {{0, 2, -1}, {0, 3, -1}}, h);
  ASSERT_EQ(b.L, h + 1);
  // Window t = 2: tokens t−h … t+1 are frames 0 (repeated) … 0, 1, 2, 3.
  for (int j = 0; j <= h + 1; ++j) {
    const int frame = std::max(0, 2 - h + j);
    const int64_t row = b.token_rows.values[size_t(j)];
    // Row r of `images` holds that frame's adapter input: compare one value.
    EXPECT_EQ(b.images.data<float>()[row * set.channels * 1024 + 5],
              half_to_float(d.inputs[size_t(frame) * size_t(set.channels) * 1024 + 5]));
    const float* ap = b.a_prev.data<float>() + j * 7;
    const float* q = b.q.data<float>() + j * 7;
    for (int c = 0; c < 7; ++c) {
      EXPECT_EQ(q[c], d.q[size_t(frame) * 7 + c]);
      const float expected = (2 - h + j) > 0 ? (d.q[size_t(frame) * 7 + c] - d.q[size_t(frame - 1) * 7 + c]) /
                                                   d.dt[size_t(frame)]
                                             : 0.f;
      EXPECT_NEAR(ap[c], expected, 1e-5 * (1 + std::abs(expected)));
    }
  }
  // The action of step t → t+1 is the finite difference over Δt_{t+1}; dt_t is that Δt.
  for (int c = 0; c < 7; ++c)
    EXPECT_NEAR(b.a_t.data<float>()[c] * b.dt_t.data<float>()[0], d.q[3 * 7 + c] - d.q[2 * 7 + c], 1e-6);
  // Frames shared by the two windows are stored once: frames 0..4 and one goal.
  EXPECT_EQ(b.images.size(0), 5 + 1);
  EXPECT_EQ(b.goal_rows.values[0], b.goal_rows.values[1]);
}

TEST(Stage1Windows, HindsightGoalsRelabelRelativeToTheGoalFrame) {
  const TrajectorySet& set = train_set();
  const ModelData& d = set.trajectories[0];
  int j = -1;
  for (int k = 0; k < d.frames; ++k)
    if (d.valid[k]) j = k;
  ASSERT_GE(j, 0);
  const WindowBatch a = make_batch(set, {{0, 1, -1}}, 10), b = make_batch(set, {{0, 1, j}}, 10);
  for (int c = 0; c < 3; ++c)
    EXPECT_NEAR(b.e_t.data<float>()[c], a.e_t.data<float>()[c] - d.e[size_t(j) * 4 + c], 1e-6);
  // Rotation: the difference re-wrapped into (−π, π].
  const double r = b.e_t.data<float>()[3] * set.sigma[3];
  EXPECT_GT(r, -M_PI - 1e-6);
  EXPECT_LE(r, M_PI + 1e-6);
  EXPECT_NEAR(std::remainder((a.e_t.data<float>()[3] - d.e[size_t(j) * 4 + 3]) * set.sigma[3] - r, 2 * M_PI),
              0, 1e-5);
  // The goal image is frame j's adapter input.
  const int64_t g = b.goal_rows.values[0];
  EXPECT_EQ(b.images.data<float>()[g * set.channels * 1024 + 7],
            half_to_float(d.inputs[size_t(j) * set.channels * 1024 + 7]));
  // Every window of an epoch appears exactly once, whatever the goals.
  const auto batches = epoch_batches(set, 16, 4, 9, 2, 0.5);
  size_t n = 0, hindsight = 0;
  for (const auto& bw : batches)
    for (const WindowRef& w : bw) ++n, hindsight += w.goal >= 0;
  EXPECT_EQ(n, set.all_windows().size());
  EXPECT_GT(hindsight, 0u);
  EXPECT_LT(hindsight, n);
}

TEST(Stage1Windows, ShiftAugmentationTranslatesTheMapsAndMovesOnlyTheTranslationLabels) {
  const TrajectorySet& set = train_set();
  // The labeler records the frame size: a cell is 1/32 of the frame, in σ units of Δx, Δy.
  ASSERT_GT(set.cell_label[0], 0);
  ASSERT_GT(set.cell_label[1], 0);
  WindowRef plain{0, 3, -1}, shifted = plain;
  shifted.shift_x = 2, shifted.shift_y = -1, shifted.goal_shift_x = -1, shifted.goal_shift_y = 3;
  const WindowBatch a = make_batch(set, {plain}, 10), b = make_batch(set, {shifted}, 10);
  ASSERT_EQ(a.m_t.data<float>()[0], 1.f);
  const float* ea = a.e_t.data<float>();
  const float* eb = b.e_t.data<float>();
  EXPECT_NEAR(eb[0], ea[0] + 3 * set.cell_label[0], 1e-5);  // (2 − (−1)) cells
  EXPECT_NEAR(eb[1], ea[1] - 4 * set.cell_label[1], 1e-5);  // (−1 − 3) cells
  EXPECT_EQ(eb[2], ea[2]);
  EXPECT_EQ(eb[3], ea[3]);
  EXPECT_NEAR(b.e_tp1.data<float>()[0], a.e_tp1.data<float>()[0] + 3 * set.cell_label[0], 1e-5);
  // Frame content: dst[c, y, x] = src[c, y − sy, x − sx], zeros where nothing enters.
  const int64_t C = set.channels, plane = C * 1024;
  const float* fa = a.images.data<float>() + a.token_rows.values[10] * plane;  // frame t of the window
  const float* fb = b.images.data<float>() + b.token_rows.values[10] * plane;
  for (int64_t c : {int64_t(0), C - 1})
    for (int y = 0; y < 32; ++y)
      for (int x = 0; x < 32; ++x) {
        const int ys = y + 1, xs = x - 2;
        const float want = ys < 32 && xs >= 0 ? fa[c * 1024 + ys * 32 + xs] : 0.f;
        ASSERT_EQ(fb[c * 1024 + y * 32 + x], want) << "c " << c << " y " << y << " x " << x;
      }
  const float* ga = a.images.data<float>() + a.goal_rows.values[0] * plane;
  const float* gb = b.images.data<float>() + b.goal_rows.values[0] * plane;
  EXPECT_EQ(gb[5 * 32 + 4], ga[2 * 32 + 5]);  // goal moved by (−1, +3)
  EXPECT_EQ(gb[1 * 32 + 4], 0.f);
  // A run shares one draw; draws stay within the bound and are a function of (seed, epoch).
  const auto batches = epoch_batches(set, 16, 4, 9, 2, 0.0, 3);
  int distinct = 0;
  for (const auto& bw : batches)
    for (const WindowRef& w : bw) {
      for (int v : {w.shift_x, w.shift_y, w.goal_shift_x, w.goal_shift_y}) {
        EXPECT_GE(v, -3);
        EXPECT_LE(v, 3);
      }
      distinct += w.shift_x != 0 || w.goal_shift_y != 0;
    }
  EXPECT_GT(distinct, 0);
  const auto again = epoch_batches(set, 16, 4, 9, 2, 0.0, 3);
  ASSERT_EQ(again.size(), batches.size());
  for (size_t i = 0; i < batches.size(); ++i)
    for (size_t k = 0; k < batches[i].size(); ++k) {
      EXPECT_EQ(again[i][k].shift_x, batches[i][k].shift_x);
      EXPECT_EQ(again[i][k].goal_shift_y, batches[i][k].goal_shift_y);
    }
  // Off unless asked for.
  for (const auto& bw : epoch_batches(set, 16, 4, 9, 2, 0.5))
    for (const WindowRef& w : bw) EXPECT_EQ(w.shift_x | w.shift_y | w.goal_shift_x | w.goal_shift_y, 0);
  // A feature file without a frame size cannot be shifted.
  TrajectorySet old = set;
  old.cell_label = {0, 0};
  EXPECT_THROW(epoch_batches(old, 16, 4, 9, 2, 0.0, 3), std::runtime_error);
}

TEST(Stage1Loss, ElementwiseSmoothL1MatchesTheReducedLossAndItsGradient) {
  Rng rng(3);
  Tensor p = Tensor::randn({5, 4}, rng, DType::F64, 2.0);
  p.set_requires_grad();
  const Tensor t = Tensor::randn({5, 4}, rng, DType::F64);
  EXPECT_NEAR(mean(smooth_l1_elementwise(p, t, 0.7)).item(), smooth_l1_loss(p, t, 0.7).item(), 1e-12);
  EXPECT_TRUE(wm::testing::gradcheck([&] { return smooth_l1_elementwise(p, t, 0.7); }, {p}));
}

TEST(Stage1Loss, GradientMatchesFiniteDifferencesInFloat64) {
  const TrajectorySet& set = train_set();
  nn::WorldModel model(tiny_model(), 1);
  model.to(DType::F64);
  WindowBatch b = make_batch(set, {{0, 0, -1}, {0, 4, -1}, {1, 2, 3}}, 10);
  for (Tensor* t :
       {&b.images, &b.q, &b.a_prev, &b.dt, &b.q_t, &b.a_t, &b.dt_t, &b.e_t, &b.e_tp1, &b.m_t, &b.m_tp1})
    *t = t->to(DType::F64);
  Stage1LossConfig cfg;
  cfg.lambda_delta = 0.7;  // the optional change term too
  // Parameters from every part the loss reaches: adapter, encoder, dynamics, error head.
  std::vector<Tensor> wrt;
  for (const NamedTensor& p : model.named_parameters())
    if (p.name == "adapter.proj.bias" || p.name == "encoder.norm.weight" || p.name == "dyn.mlp.1.bias" ||
        p.name == "err.mlp.0.bias" || p.name == "adapter.pw1.bias")
      wrt.push_back(p.tensor);
  ASSERT_EQ(wrt.size(), 5u) << "parameter names changed";
  // The next-latent target is a stop-gradient: the analytic gradient treats it as a constant, which is the
  // gradient of the loss with the target held at its current value.
  const Tensor target = stage1_forward(model, b, cfg).z_target.detach().clone();
  std::vector<Tensor> analytic;
  model.zero_grad();
  stage1_forward(model, b, cfg).loss.backward();
  for (const Tensor& p : wrt) analytic.push_back(p.grad().clone());
  model.zero_grad();
  stage1_forward(model, b, cfg, target).loss.backward();
  for (size_t i = 0; i < wrt.size(); ++i)
    EXPECT_EQ(0,
              std::memcmp(analytic[i].raw_data(), wrt[i].grad().raw_data(), size_t(analytic[i].numel()) * 8));
  model.zero_grad();
  EXPECT_TRUE(wm::testing::gradcheck([&] { return stage1_forward(model, b, cfg, target).loss; }, wrt,
                                     {1e-6, 1e-7, 1e-4}));
}

// The next-latent target of window t is the encoder on frames t−h+1 … t+1; stage1_forward takes it from the
// batch's window t+1 (same trajectory and shift; the goal does not matter) where there is one and encodes
// the rest. Either way it must be the encoder on those frames.
TEST(Stage1Loss, NextLatentTargetIsTheEncoderOnTheNextFramesWhetherReusedOrEncoded) {
  const TrajectorySet& set = train_set();
  nn::WorldModel model(tiny_model(), 6);
  // Runs of 4 consecutive windows with hindsight goals and shifts, and a hand-made batch: window 3 and 4 of
  // trajectory 0 with different goals (reused), window 6 whose successor is shifted (not reused), the
  // shifted window 7, and a run's last window.
  std::vector<std::vector<WindowRef>> batches = epoch_batches(set, 16, 4, 9, 1, 0.5, 2);
  batches.resize(2);
  WindowRef w6{0, 6, -1}, w7{0, 7, -1};
  w7.shift_x = 1;
  batches.push_back({{0, 3, -1}, {0, 4, 5}, w6, w7, {1, 2, -1}});
  int64_t reused = 0, encoded = 0;
  for (const auto& windows : batches) {
    const WindowBatch b = make_batch(set, windows, 10);
    const std::vector<int64_t> next = successor_windows(b);
    for (int64_t s = 0; s < b.B; ++s) {
      const WindowRef& w = windows[size_t(s)];
      if (next[size_t(s)] < 0) {
        ++encoded;
        for (const WindowRef& o : windows)
          EXPECT_FALSE(o.traj == w.traj && o.t == w.t + 1 && o.shift_x == w.shift_x &&
                       o.shift_y == w.shift_y);
        continue;
      }
      ++reused;
      const WindowRef& n = windows[size_t(next[size_t(s)])];
      EXPECT_EQ(n.traj, w.traj);
      EXPECT_EQ(n.t, w.t + 1);
      EXPECT_EQ(n.shift_x, w.shift_x);
      EXPECT_EQ(n.shift_y, w.shift_y);
    }
    const Stage1Outputs o = stage1_forward(model, b, {});
    NoGradGuard no_grad;
    const Tensor v =
        index_select(model.adapter->forward(b.images), 0, b.token_rows).reshape({b.B, b.L + 1, -1});
    const Tensor direct = model.encoder->forward(v.narrow(1, 1, b.L), b.q.narrow(1, 1, b.L),
                                                 b.a_prev.narrow(1, 1, b.L), b.dt.narrow(1, 1, b.L));
    ASSERT_EQ(o.z_target.shape(), direct.shape());
    const std::vector<float> got = o.z_target.to_floats(), want = direct.to_floats();
    for (size_t k = 0; k < got.size(); ++k) ASSERT_NEAR(got[k], want[k], 1e-5 * (1 + std::abs(want[k]))) << k;
    EXPECT_FALSE(o.z_target.requires_grad());
  }
  const std::vector<int64_t> hand = successor_windows(make_batch(set, batches.back(), 10));
  EXPECT_EQ(hand, (std::vector<int64_t>{1, -1, -1, -1, -1}));
  EXPECT_GT(reused, 0);
  EXPECT_GT(encoded, 0);
  // A batch without its windows (built by hand) encodes every target.
  WindowBatch anonymous = make_batch(set, batches.back(), 10);
  anonymous.windows.clear();
  EXPECT_EQ(successor_windows(anonymous), std::vector<int64_t>(5, -1));
}

TEST(Stage1Loss, WeightsSwitchTermsAndMasksSilenceInvalidLabels) {
  const TrajectorySet& set = train_set();
  nn::WorldModel model(tiny_model(), 2);
  const WindowBatch b = make_batch(set, {{0, 1, -1}, {1, 2, -1}, {2, 0, -1}}, 10);
  Stage1LossConfig full, no_next = full, none = full;
  no_next.lambda_f = 0, none.lambda_e = none.lambda_f = 0;
  const Stage1Outputs o = stage1_forward(model, b, full);
  EXPECT_NEAR(o.loss.item(),
              o.l_z_smooth_l1.item() + o.l_z_cosine.item() + o.l_e_current.item() + 0.5 * o.l_e_next.item(),
              1e-6);
  EXPECT_NEAR(stage1_forward(model, b, no_next).loss.item(),
              o.l_z_smooth_l1.item() + o.l_z_cosine.item() + o.l_e_current.item(), 1e-6);
  EXPECT_NEAR(stage1_forward(model, b, none).loss.item(), o.l_z_smooth_l1.item() + o.l_z_cosine.item(), 1e-6);
  // The change term: the predicted change against the labeled one, over samples with both labels valid.
  Stage1LossConfig delta = full;
  delta.lambda_delta = 2;
  const Stage1Outputs od = stage1_forward(model, b, delta);
  double want = 0, count = 0;
  for (int64_t s = 0; s < b.B; ++s) {
    if (b.m_t.data<float>()[s] * b.m_tp1.data<float>()[s] == 0) continue;
    for (int c = 0; c < 4; ++c) {
      const double d = (od.e_hat_tp1.data<float>()[s * 4 + c] - od.e_hat_t.data<float>()[s * 4 + c]) -
                       (b.e_tp1.data<float>()[s * 4 + c] - b.e_t.data<float>()[s * 4 + c]);
      want += std::abs(d) < 1 ? 0.5 * d * d : std::abs(d) - 0.5, ++count;
    }
  }
  ASSERT_GT(count, 0);
  EXPECT_NEAR(od.l_e_delta.item(), want / count, 1e-5);
  EXPECT_NEAR(od.loss.item(), o.loss.item() + 2 * od.l_e_delta.item(), 1e-5);
  // A label whose mask is 0 does not count, whatever its value.
  WindowBatch poisoned = b;
  poisoned.e_t = b.e_t.clone(), poisoned.m_t = b.m_t.clone();
  poisoned.m_t.data<float>()[1] = 0;
  for (int c = 0; c < 4; ++c) poisoned.e_t.data<float>()[4 + c] = 1e6f;
  WindowBatch dropped = poisoned;
  dropped.e_t = b.e_t.clone();
  dropped.m_t = poisoned.m_t;
  EXPECT_EQ(stage1_forward(model, poisoned, full).loss.item(),
            stage1_forward(model, dropped, full).loss.item());
}

// Nothing but model inputs and labels reaches a batch: poisoning every other field of the feature file
// (mask warps, match counts, the goal mask and centroid) and the labels of invalid frames leaves the
// batch and the loss bit-identical. The feature file holds no goal joint state or other simulator ground
// truth to poison, and features_path() moved the raw file (which does) away before any of this runs.
TEST(Stage1Inputs, PoisonedDiagnosticsAndGroundTruthNeverReachTheLoss) {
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
  std::vector<WindowRef> w;
  for (const WindowRef& r : a.all_windows()) w.push_back(r);
  const WindowBatch x = make_batch(a, w, 10), y = make_batch(b, w, 10);
  nn::WorldModel model(tiny_model(), 4);
  EXPECT_EQ(stage1_forward(model, x, {}).loss.item(), stage1_forward(model, y, {}).loss.item());
  for (const auto& [p, q] : std::vector<std::pair<Tensor, Tensor>>{{x.images, y.images},
                                                                   {x.q, y.q},
                                                                   {x.a_prev, y.a_prev},
                                                                   {x.dt, y.dt},
                                                                   {x.e_t, y.e_t},
                                                                   {x.e_tp1, y.e_tp1}})
    EXPECT_EQ(0, std::memcmp(p.raw_data(), q.raw_data(), size_t(p.numel()) * 4));
}

TEST(Stage1Inputs, ProprioNormBringsTheTrainingInputsToUnitScaleAndTravelsWithTheWeights) {
  const TrajectorySet& set = train_set();
  nn::WorldModel model(tiny_model(), 3);
  // Identity until fitted: the paper's model.
  const WindowBatch b = make_batch(set, {{0, 2, -1}, {1, 5, -1}}, 10);
  EXPECT_EQ(model.encoder->proprio->q(b.q).to_vector(), b.q.to_vector());
  fit_proprio_norm(model, set);
  // Over every training frame: normalized q has mean 0 and variance 1 per joint, actions RMS 1.
  std::vector<float> q, a, step;
  for (const ModelData& d : set.trajectories)
    for (int64_t k = 0; k < d.frames; ++k)
      for (int j = 0; j < 7; ++j) {
        q.push_back(d.q[size_t(k * 7 + j)]);
        if (k > 0) a.push_back(d.a_prev[size_t(k * 7 + j)]), step.push_back(a.back() * d.dt[size_t(k)]);
      }
  const int64_t nq = int64_t(q.size()) / 7, na = int64_t(a.size()) / 7;
  auto moments = [](const Tensor& t, int j, double* mean, double* sq) {
    const std::vector<double> v = t.to_vector();
    double s = 0, s2 = 0;
    const size_t n = v.size() / 7;
    for (size_t i = 0; i < n; ++i) s += v[i * 7 + j], s2 += v[i * 7 + j] * v[i * 7 + j];
    *mean = s / double(n), *sq = s2 / double(n);
  };
  const Tensor qn =
      model.encoder->proprio->q(Tensor::from_vector(std::vector<double>(q.begin(), q.end()), {nq, 7}));
  const Tensor an =
      model.encoder->proprio->action(Tensor::from_vector(std::vector<double>(a.begin(), a.end()), {na, 7}));
  const Tensor sn =
      model.dyn->proprio->action(Tensor::from_vector(std::vector<double>(step.begin(), step.end()), {na, 7}));
  for (int j = 0; j < 7; ++j) {
    double m, sq;
    moments(qn, j, &m, &sq);
    EXPECT_NEAR(m, 0, 1e-4) << "joint " << j;
    EXPECT_NEAR(sq, 1, 1e-3) << "joint " << j;
    moments(an, j, &m, &sq);
    EXPECT_NEAR(sq, 1, 1e-3) << "joint " << j;
    moments(sn, j, &m, &sq);
    EXPECT_NEAR(sq, 1, 1e-3) << "joint " << j;
  }
  // The statistics are buffers: saved with the weights, restored by name, never trained.
  const std::string path = (dir() / "proprio.safetensors").string();
  model.save(path);
  nn::WorldModel other(tiny_model(), 3);
  EXPECT_NE(other.dyn->proprio->action_scale.to_vector(), model.dyn->proprio->action_scale.to_vector());
  other.load(path);
  EXPECT_EQ(other.dyn->proprio->action_scale.to_vector(), model.dyn->proprio->action_scale.to_vector());
  EXPECT_EQ(other.encoder->proprio->q_mean.to_vector(), model.encoder->proprio->q_mean.to_vector());
  for (const NamedTensor& p : model.named_parameters())
    EXPECT_EQ(p.name.find(".proprio."), std::string::npos);
  // It changes what the model computes from the same batch.
  nn::WorldModel plain(tiny_model(), 3);
  const Stage1LossConfig cfg;
  EXPECT_NE(stage1_forward(model, b, cfg).loss.item(), stage1_forward(plain, b, cfg).loss.item());
}

TEST(Stage1Train, SameSeedSameWeightsAndAKilledRunResumesExactly) {
  const std::string cfg = write_config("det");
  int code = 0;
  std::string log = cli("train --config " + cfg + " --out " + fresh("a"), &code);
  ASSERT_EQ(code, 0) << log;
  log = cli("train --config " + cfg + " --out " + fresh("b"), &code);
  ASSERT_EQ(code, 0) << log;
  expect_same_tensors((dir() / "a/best.safetensors").string(), (dir() / "b/best.safetensors").string());
  expect_same_tensors((dir() / "a/checkpoint.safetensors").string(),
                      (dir() / "b/checkpoint.safetensors").string());
  EXPECT_TRUE(fs::exists(dir() / "a/curves.png"));

  // Killed (SIGKILL) right after step 5: the last checkpoint is at step 3, mid-epoch.
  const std::string c = fresh("c");
  log = cli("train --config " + cfg + " --out " + c, &code, "WMVS_FAULT_KILL_AFTER_STEP=5 ");
  ASSERT_EQ(code, 128 + SIGKILL) << log;
  log = cli("train --config " + cfg + " --out " + c, &code);
  EXPECT_NE(code, 0);
  EXPECT_NE(log.find("--resume"), std::string::npos) << log;
  log = cli("train --config " + cfg + " --out " + c + " --resume", &code);
  ASSERT_EQ(code, 0) << log;
  expect_same_tensors((dir() / "a/checkpoint.safetensors").string(), c + "/checkpoint.safetensors");
  expect_same_tensors((dir() / "a/best.safetensors").string(), c + "/best.safetensors");
  EXPECT_EQ(wm::testing::read_file((dir() / "a/metrics.jsonl").string()),
            wm::testing::read_file(c + "/metrics.jsonl"));
  // A finished run resumed again does nothing and changes nothing.
  const std::string before = wm::testing::read_file(c + "/checkpoint.safetensors");
  log = cli("train --config " + cfg + " --out " + c + " --resume", &code);
  EXPECT_EQ(code, 0) << log;
  EXPECT_NE(log.find("already finished"), std::string::npos) << log;
  EXPECT_EQ(before, wm::testing::read_file(c + "/checkpoint.safetensors"));

  // Another seed gives other weights.
  const std::string other = write_config("seed6", [](nlohmann::json& j) { j["train"]["seed"] = 6; });
  log = cli("train --config " + other + " --out " + fresh("d"), &code);
  ASSERT_EQ(code, 0) << log;
  EXPECT_NE(wm::testing::read_file((dir() / "a/best.safetensors").string()),
            wm::testing::read_file((dir() / "d/best.safetensors").string()));

  // Evaluation: a report whose baseline numbers match an independent computation from the feature file.
  const std::string md_log =
      cli("eval --config " + cfg + " --out " + (dir() / "a").string() + " --split test", &code);
  ASSERT_EQ(code, 0) << md_log;
  EXPECT_NE(md_log.find("no change"), std::string::npos);
  const nlohmann::json r =
      nlohmann::json::parse(wm::testing::read_file((dir() / "a/eval_test.json").string()));
  auto reader = data::FeatureDatasetReader::open(features_path());
  const TrajectorySet test =
      TrajectorySet::load(*reader, reader->info().split.test, ActionSource::kFiniteDifference);
  double sum = 0;
  int64_t n = 0;
  for (const ModelData& d : test.trajectories)
    for (int64_t t = 0; t + 1 < d.frames; ++t)
      if (d.valid[t] && d.valid[t + 1]) {
        for (int k = 0; k < 4; ++k) sum += std::abs(d.e[(t + 1) * 4 + k] - d.e[t * 4 + k]);
        ++n;
      }
  ASSERT_GT(n, 0);
  EXPECT_EQ(int64_t(r["next_error_mae"]["samples"]), n);
  EXPECT_NEAR(double(r["next_error_mae"]["no_change"]["mean"]), sum / double(4 * n), 1e-6);
  EXPECT_TRUE(fs::exists(dir() / "a/eval_test.md"));
}

TEST(Stage1Train, BadConfigsAndMismatchedDataAreRefusedWithTheReason) {
  int code = 0;
  std::string log = cli(
      "train --config " + write_config("typo", [](nlohmann::json& j) { j["train"]["patiance"] = 3; }), &code);
  EXPECT_NE(code, 0);
  EXPECT_NE(log.find("patiance"), std::string::npos) << log;
  log = cli("train --config " +
                write_config("bb", [](nlohmann::json& j) { j["data"]["backbone"] = "dinov2_vits14"; }),
            &code);
  EXPECT_NE(code, 0);
  EXPECT_NE(log.find("dinov2_vits14"), std::string::npos) << log;
  EXPECT_NE(log.find("oriented_gradients"), std::string::npos) << log;
  log = cli("train --config " + write_config("sigma",
                                             [](nlohmann::json& j) {
                                               j["data"]["sigma"] = {0.1, 0.1, 0.1, 0.1};
                                             }),
            &code);
  EXPECT_NE(code, 0);
  EXPECT_NE(log.find("σ"), std::string::npos) << log;
  log =
      cli("train --config " + write_config("chan", [](nlohmann::json& j) { j["model"]["in_channels"] = 34; }),
          &code);
  EXPECT_NE(code, 0);  // not a config key: sizes of the data are not the config's to choose
  EXPECT_NE(log.find("in_channels"), std::string::npos) << log;
  log = cli("train --config " + write_config("heads", [](nlohmann::json& j) { j["model"]["heads"] = 3; }),
            &code);
  EXPECT_NE(code, 0);
  EXPECT_NE(log.find("heads"), std::string::npos) << log;
  log =
      cli("train --config " +
              write_config("nofile", [](nlohmann::json& j) { j["data"]["features"] = "/nonexistent/f.h5"; }),
          &code);
  EXPECT_NE(code, 0);
  EXPECT_NE(log.find("/nonexistent/f.h5"), std::string::npos) << log;
  // Shift augmentation on a feature file that predates the frame-size attributes.
  const std::string old_file = (dir() / "no_frame_size.h5").string();
  fs::copy_file(features_path(), old_file, fs::copy_options::overwrite_existing);
  {
    H5::H5File f(old_file, H5F_ACC_RDWR);
    f.removeAttr("frame_width");
    f.removeAttr("frame_height");
  }
  log = cli("train --config " + write_config("shift_old",
                                             [&](nlohmann::json& j) {
                                               j["data"]["features"] = old_file;
                                               j["train"]["shift_cells"] = 2;
                                             }),
            &code);
  EXPECT_NE(code, 0);
  EXPECT_NE(log.find("no_frame_size.h5"), std::string::npos) << log;
  EXPECT_NE(log.find("frame size"), std::string::npos) << log;

  // Resuming with a changed config is refused and leaves the run untouched.
  const std::string cfg = write_config("resume_a", [](nlohmann::json& j) { j["train"]["max_epochs"] = 1; });
  const std::string out = fresh("r");
  log = cli("train --config " + cfg + " --out " + out, &code);
  ASSERT_EQ(code, 0) << log;
  const std::string before = wm::testing::read_file(out + "/checkpoint.safetensors");
  const std::string changed = write_config("resume_b", [](nlohmann::json& j) {
    j["train"]["max_epochs"] = 1;
    j["loss"]["lambda_f"] = 0.0;
  });
  log = cli("train --config " + changed + " --out " + out + " --resume", &code);
  EXPECT_NE(code, 0);
  EXPECT_NE(log.find("different config"), std::string::npos) << log;
  EXPECT_EQ(before, wm::testing::read_file(out + "/checkpoint.safetensors"));

  // Weights evaluated against data with another σ / channel map / backbone are refused, naming the field.
  nlohmann::json stored = {{"backbone", "oriented_gradients_v1(cell=10)"},
                           {"sigma", {0.1, 0.2, 0.3, 0.4}},
                           {"channel_map", "00ff"}};
  nlohmann::json actual = stored;
  actual["channel_map"] = "0100";
  try {
    check_fingerprint(stored, actual, "best.safetensors");
    ADD_FAILURE() << "a different channel map was accepted";
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("channel_map"), std::string::npos) << e.what();
  }
  actual = stored;
  actual["sigma"] = {0.1, 0.2, 0.3, 0.5};
  EXPECT_THROW(check_fingerprint(stored, actual, "best.safetensors"), std::runtime_error);
  EXPECT_NO_THROW(check_fingerprint(stored, stored, "best.safetensors"));
  // A model-size mismatch between weights and config is refused by eval.
  const std::string bigger = write_config("resume_c", [](nlohmann::json& j) {
    j["train"]["max_epochs"] = 1;
    j["model"]["ff"] = 64;
  });
  log = cli("eval --config " + bigger + " --out " + out + " --split val", &code);
  EXPECT_NE(code, 0);
  EXPECT_NE(log.find("model sizes"), std::string::npos) << log;
}
