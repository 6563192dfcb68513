// The VSNet-E2H baseline: the network's gradients (the project's gradcheck harness), its configuration and
// input checks, the forward-kinematics labels and the tool offset they use, a tiny training run on the tiny
// simulated raw dataset (the loss falls; the same seed gives the same weight bytes through the API, the CLI
// and a run killed mid-epoch and resumed; another seed other weights), the estimator on what training wrote
// and its refusal of truncated, corrupted and mismatched files, and the command line's --help and strict
// config.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <functional>
#include <string>

#include "cli_util.h"
#include "core/autograd.h"
#include "core/ops/shape_ops.h"
#include "core/safetensors.h"
#include "gradcheck.h"
#include "nn/vsnet.h"
#include "stage_fixture.h"
#include "train/vsnet_estimator.h"
#include "train/vsnet_training.h"

using namespace wm;
namespace fs = std::filesystem;
using wm::testing::gradcheck;
using wm::testing::leaf;

namespace {

const std::string kSource = WMVS_SOURCE_DIR;
const std::string kTinyConfig = kSource + "/configs/baselines/vsnet_tiny.json";

fs::path dir() { return wm::testing::scratch_dir("wmvs_test_vsnet"); }

std::string message_of(const std::function<void()>& f) {
  try {
    f();
  } catch (const std::exception& e) {
    return e.what();
  }
  return "(no exception)";
}

// The RM75's modified DH chain written out (SPEC §3), then the mount: an independent forward kinematics.
deploy::Pose direct_tool(const data::Joints& q, double mount) {
  const double kDeg = 3.14159265358979323846 / 180.0;
  const double alpha[7] = {0, -90, 90, -90, 90, -90, 90}, d[7] = {0.2405, 0, 0.256, 0, 0.210, 0, 0.144};
  Eigen::Matrix4d T = Eigen::Matrix4d::Identity();
  for (int i = 0; i < 7; ++i) {
    const double ca = std::cos(alpha[i] * kDeg), sa = std::sin(alpha[i] * kDeg);
    const double ct = std::cos(q[size_t(i)]), st = std::sin(q[size_t(i)]);
    Eigen::Matrix4d A;  // RotX(α)·TransX(0)·RotZ(θ)·TransZ(d)
    A << ct, -st, 0, 0, st * ca, ct * ca, -sa, -sa * d[i], st * sa, ct * sa, ca, ca * d[i], 0, 0, 0, 1;
    T = T * A;
  }
  Eigen::Matrix4d M = Eigen::Matrix4d::Identity();
  M(2, 3) = mount;
  deploy::Pose p;
  p.matrix() = T * M;
  return p;
}

// Largest entry of |a − b|, element by element (GCC 12 warns falsely on Eigen's vectorized 4×4
// max-reduction).
double max_abs_diff(const Eigen::Matrix4d& a, const Eigen::Matrix4d& b) {
  double m = 0;
  for (int r = 0; r < 4; ++r)
    for (int c = 0; c < 4; ++c) m = std::max(m, std::abs(a(r, c) - b(r, c)));
  return m;
}

data::Joints random_joints(Rng& rng) {
  data::Joints q;
  for (double& v : q) v = rng.uniform(-1.2, 1.2);
  return q;
}

struct TinyRun {
  std::string raw, api_dir, cli_dir, cli_log;
  int cli_code = -1;
};

// The tiny raw dataset, trained once through the API and once through the CLI (same config and seed).
const TinyRun& tiny_run() {
  static const TinyRun r = [] {
    TinyRun t;
    t.raw = wm::testing::tiny_raw_file(dir());
    t.api_dir = (dir() / "api_run").string();
    t.cli_dir = (dir() / "cli_run").string();
    // ctest runs every test in its own process: the runs are kept while newer than this executable.
    const fs::path stamp = dir() / "runs_complete", log = dir() / "cli_train.txt";
    if (wm::testing::fresh_stamp(stamp)) {
      std::ifstream(stamp) >> t.cli_code;
      t.cli_log = wm::testing::read_file(log.string());
      return t;
    }
    fs::remove_all(stamp);
    fs::remove_all(t.api_dir);
    fs::remove_all(t.cli_dir);
    train::VsNetRunOptions run;
    run.raw = t.raw, run.out = t.api_dir, run.show_progress = false;
    train::train_vsnet(train::load_vsnet_config(kTinyConfig), run);
    t.cli_log = wm::testing::run_cli(
        "train-vsnet --config " + kTinyConfig + " --raw " + t.raw + " --out " + t.cli_dir, &t.cli_code,
        log.string());
    std::ofstream(stamp) << t.cli_code << "\n";
    return t;
  }();
  return r;
}

std::string api_weights() { return tiny_run().api_dir + "/vsnet.safetensors"; }

}  // namespace

// ------------------------------------------------------------------------------------------- the network

TEST(VsNetModule, GradientsThroughTrunkFusionAndQuaternionNormalization) {
  nn::VsNet net(nn::VsNetConfig::tiny(), 3);
  net.to(DType::F64);
  const nn::VsNetConfig& c = net.cfg;
  Tensor cur = leaf({2, 3, c.image_height, c.image_width}, 11);  // (2,3,12,16)
  Tensor goal = leaf({2, 3, c.image_height, c.image_width}, 12);
  std::vector<Tensor> wrt = net.parameters();
  wrt.push_back(cur), wrt.push_back(goal);
  EXPECT_TRUE(gradcheck(
      [&] {
        const nn::VsNetOutput o = net.forward(cur, goal);
        return concat({o.t, o.q}, 1);  // (2,7)
      },
      wrt));
}

TEST(VsNetModule, NamesShapesSeedAndUnitQuaternion) {
  const nn::VsNetConfig cfg;  // the default (configs/baselines/vsnet.json)
  nn::VsNet a(cfg, 5), b(cfg, 5), c(cfg, 6);
  const auto pa = a.named_parameters(), pb = b.named_parameters(), pc = c.named_parameters();
  ASSERT_EQ(pa.size(), 2 * cfg.channels.size() + 2 + 2 * (cfg.hidden.size() + 1));
  EXPECT_EQ(pa.front().name, "trunk.conv0.weight");
  EXPECT_EQ(pa[2 * cfg.channels.size()].name, "trunk.proj.weight");
  EXPECT_EQ(pa.back().name, "head.fc2.bias");
  EXPECT_EQ(pa[2 * cfg.channels.size()].tensor.shape(), Shape({256, 128 * 3 * 4}));
  EXPECT_EQ(pa[0].tensor.to_vector(), pb[0].tensor.to_vector());
  EXPECT_NE(pa[0].tensor.to_vector(), pc[0].tensor.to_vector());
  EXPECT_LT(a.num_parameters(), 1'000'000);

  NoGradGuard ng;
  Rng rng(1);
  const Tensor x = Tensor::randn({3, 3, cfg.image_height, cfg.image_width}, rng);
  const Tensor y = Tensor::randn({3, 3, cfg.image_height, cfg.image_width}, rng);
  const nn::VsNetOutput o = a.forward(x, y);
  ASSERT_EQ(o.t.shape(), Shape({3, 3}));
  ASSERT_EQ(o.q.shape(), Shape({3, 4}));
  const std::vector<double> q = o.q.to_vector();
  for (int p = 0; p < 3; ++p) {
    double n2 = 0;
    for (int k = 0; k < 4; ++k) n2 += q[size_t(4 * p + k)] * q[size_t(4 * p + k)];
    EXPECT_NEAR(n2, 1.0, 1e-5);
  }
  // Features of the pair computed separately give the same output: the estimator's goal caching is exact.
  const nn::VsNetOutput s = a.head(a.features(x), a.features(y));
  EXPECT_EQ(s.t.to_vector(), o.t.to_vector());
}

TEST(VsNetModule, RefusesBadConfigsAndInputs) {
  nn::VsNetConfig c;
  c.kernels = {5, 3};
  EXPECT_NE(message_of([&] { nn::VsNet n(c, 0); }).find("same length"), std::string::npos);
  c = nn::VsNetConfig();
  c.pool_h = 20;
  EXPECT_NE(message_of([&] { nn::VsNet n(c, 0); }).find("smaller than the pooling grid"), std::string::npos);
  nn::VsNet net(nn::VsNetConfig::tiny(), 0);
  const std::string m = message_of([&] { net.features(Tensor::zeros({1, 3, 8, 8})); });
  EXPECT_NE(m.find("(N,3,12,16)"), std::string::npos) << m;
  // The JSON form round-trips and requires every key.
  const nlohmann::json j = nn::vsnet_config_json(nn::VsNetConfig::tiny());
  EXPECT_EQ(nn::vsnet_config_json(nn::vsnet_config_from_json(j, "x")), j);
  nlohmann::json k = j;
  k.erase("pool_w");
  EXPECT_NE(message_of([&] { nn::vsnet_config_from_json(k, "w.safetensors"); }).find("w.safetensors"),
            std::string::npos);
}

TEST(VsNetModule, InputNormalizationAndDownscale) {
  cv::Mat rgb(48, 64, CV_8UC3, cv::Scalar(255, 0, 128));  // R G B
  const std::vector<uint8_t> small = train::vsnet_downscale(rgb, 16, 12);
  ASSERT_EQ(small.size(), size_t(3 * 16 * 12));
  EXPECT_EQ(small[0], 255);
  EXPECT_EQ(small[16 * 12], 0);
  EXPECT_EQ(small[2 * 16 * 12], 128);
  const Tensor x = nn::vsnet_input({small.data()}, 12, 16);  // (1,3,12,16)
  EXPECT_NEAR(x.at({0, 0, 5, 5}), (1.0 - 0.485) / 0.229, 1e-5);
  EXPECT_NEAR(x.at({0, 1, 0, 0}), (0.0 - 0.456) / 0.224, 1e-5);
  EXPECT_NEAR(x.at({0, 2, 11, 15}), (128 / 255.0 - 0.406) / 0.225, 1e-5);
  EXPECT_THROW(train::vsnet_downscale(cv::Mat(4, 4, CV_8UC1), 2, 2), std::invalid_argument);
}

// ---------------------------------------------------------------------------------------------- labels

TEST(VsNetLabels, RelativeToolPoseMatchesDirectForwardKinematics) {
  const double mount = 0.06;
  deploy::Pose m = deploy::Pose::Identity();
  m.translate(Eigen::Vector3d(0, 0, mount));
  const deploy::RM75Kinematics kin(m);
  Rng rng(4);
  for (int trial = 0; trial < 20; ++trial) {
    const data::Joints a = random_joints(rng), b = random_joints(rng);
    const deploy::Pose label = train::vsnet_label(kin, a, b);
    const Eigen::Matrix4d expect = (direct_tool(a, mount).inverse() * direct_tool(b, mount)).matrix();
    EXPECT_LT(max_abs_diff(label.matrix(), expect), 1e-10) << "trial " << trial;
    // The goal pose in the current frame: current · label = goal.
    EXPECT_LT(max_abs_diff((kin.tool(a) * label).matrix(), kin.tool(b).matrix()), 1e-10);
    const deploy::Pose same = train::vsnet_label(kin, a, a);
    EXPECT_LT(max_abs_diff(same.matrix(), Eigen::Matrix4d::Identity()), 1e-12);
    const train::PoseError e = train::pose_error(same, deploy::Pose::Identity());
    EXPECT_LT(e.translation_mm, 1e-9);
    EXPECT_LT(e.rotation_deg, 1e-6);
  }
  // pose_error: 10 mm along x and 30° about z.
  deploy::Pose p = deploy::Pose::Identity();
  p.translate(Eigen::Vector3d(0.01, 0, 0));
  p.rotate(Eigen::AngleAxisd(30 * 3.14159265358979323846 / 180, Eigen::Vector3d::UnitZ()));
  const train::PoseError e = train::pose_error(p, deploy::Pose::Identity());
  EXPECT_NEAR(e.translation_mm, 10.0, 1e-9);
  EXPECT_NEAR(e.rotation_deg, 30.0, 1e-9);
}

TEST(VsNetLabels, ToolOffsetComesFromTheCollectionConfig) {
  data::DatasetInfo info;
  info.source = "simulator";
  info.config_json = R"({"seed": 1, "rig": {"robot": {"mount_offset": 0.08}}})";
  EXPECT_NEAR(train::dataset_flange_T_tool(info, std::nullopt, "raw.h5", "c.json").translation().z(), 0.08,
              1e-15);
  EXPECT_NEAR(train::dataset_flange_T_tool(info, 0.08, "raw.h5", "c.json").translation().z(), 0.08, 1e-15);
  std::string m = message_of([&] { train::dataset_flange_T_tool(info, 0.05, "raw.h5", "c.json"); });
  EXPECT_NE(m.find("c.json"), std::string::npos) << m;
  EXPECT_NE(m.find("0.08"), std::string::npos) << m;
  // Absent from the collection config: the collector's (SimRig's) default.
  info.config_json = R"({"seed": 1})";
  EXPECT_NEAR(train::dataset_flange_T_tool(info, std::nullopt, "raw.h5", "c.json").translation().z(),
              deploy::SimRigConfig().mount_offset, 1e-15);
  // An imported real-robot dataset records none: the config must give it.
  info.source = "import:/logs";
  info.config_json = "";
  m = message_of([&] { train::dataset_flange_T_tool(info, std::nullopt, "raw.h5", "c.json"); });
  EXPECT_NE(m.find("data.mount_offset"), std::string::npos) << m;
  EXPECT_NEAR(train::dataset_flange_T_tool(info, 0.1, "raw.h5", "c.json").translation().z(), 0.1, 1e-15);
}

// -------------------------------------------------------------------------------------------- training

TEST(VsNetTraining, TinyRunLowersTheLossAndWritesWeightsAndReport) {
  const TinyRun& r = tiny_run();
  const fs::path d = r.api_dir;
  for (const char* f : {"vsnet.safetensors", "report.json", "report.md", "metrics.jsonl", "best.safetensors"})
    EXPECT_TRUE(fs::exists(d / f)) << f;
  // Mean training loss of the first epoch against the last.
  std::ifstream in(d / "metrics.jsonl");
  std::string line;
  std::vector<double> epoch_loss;
  while (std::getline(in, line)) {
    const nlohmann::json j = nlohmann::json::parse(line);
    if (j["kind"] == "epoch") epoch_loss.push_back(j["train_loss"].get<double>());
  }
  ASSERT_GE(epoch_loss.size(), 4u);
  EXPECT_LT(epoch_loss.back(), 0.8 * epoch_loss.front())
      << "first " << epoch_loss.front() << " last " << epoch_loss.back();
  const nlohmann::json rep = nlohmann::json::parse(wm::testing::read_file((d / "report.json").string()));
  EXPECT_EQ(rep["split"], "test");
  EXPECT_GT(rep["to_final"]["pairs"].get<int64_t>(), 0);
  EXPECT_GT(rep["grid"]["pairs"].get<int64_t>(), 0);
  EXPECT_TRUE(std::isfinite(rep["to_final"]["translation_mm"]["mean"].get<double>()));
  EXPECT_GT(rep["to_final"]["identity_translation_mm"]["mean"].get<double>(), 1.0);
  // The simulated dataset has ground truth: the recorded goal images are evaluated too (never trained on).
  ASSERT_TRUE(rep.contains("to_goal_image"));
  EXPECT_EQ(rep["to_goal_image"]["pairs"].get<int64_t>(), rep["to_final"]["pairs"].get<int64_t>() + 2);
  EXPECT_NE(wm::testing::read_file((d / "report.md").string()).find("| to_final |"), std::string::npos);
}

TEST(VsNetTraining, SameSeedSameWeightBytesThroughApiAndCli) {
  const TinyRun& r = tiny_run();
  ASSERT_EQ(r.cli_code, 0) << r.cli_log;
  EXPECT_NE(r.cli_log.find("vsnet.safetensors"), std::string::npos) << r.cli_log;
  EXPECT_NE(r.cli_log.find("rotation"), std::string::npos) << r.cli_log;
  wm::testing::expect_same_tensors(api_weights(), r.cli_dir + "/vsnet.safetensors");
  // Rerunning a finished run is refused without --resume (the checkpoint is there).
  int code = 0;
  const std::string log =
      wm::testing::run_cli("train-vsnet --config " + kTinyConfig + " --raw " + r.raw + " --out " + r.cli_dir,
                           &code, (dir() / "cli_again.txt").string());
  EXPECT_NE(code, 0);
  EXPECT_NE(log.find("--resume"), std::string::npos) << log;
}

TEST(VsNetTraining, KilledAndResumedEndsWithTheSameWeights) {
  const TinyRun& r = tiny_run();
  const std::string out = (dir() / "resumed_run").string();
  fs::remove_all(out);
  const std::string args = "train-vsnet --config " + kTinyConfig + " --raw " + r.raw + " --out " + out;
  int code = 0;
  std::string log =
      wm::testing::run_cli(args, &code, (dir() / "killed.txt").string(), "WMVS_FAULT_KILL_AFTER_STEP=23 ");
  EXPECT_EQ(code, 128 + 9) << log;  // SIGKILL right after step 23 (mid-epoch; checkpoint at step 20)
  EXPECT_FALSE(fs::exists(out + "/vsnet.safetensors"));
  log = wm::testing::run_cli(args + " --resume", &code, (dir() / "resumed.txt").string());
  ASSERT_EQ(code, 0) << log;
  wm::testing::expect_same_tensors(api_weights(), out + "/vsnet.safetensors");
}

TEST(VsNetTraining, ASeedChangesTheWeights) {
  const TinyRun& r = tiny_run();
  nlohmann::json cfg = nlohmann::json::parse(wm::testing::read_file(kTinyConfig));
  cfg["base"] = kSource + "/configs/baselines/vsnet.json";
  cfg["train"]["seed"] = 1;
  cfg["train"]["max_steps"] = 2;
  const std::string path = (dir() / "seed1.json").string();
  std::ofstream(path) << cfg.dump(2);
  const std::string out = (dir() / "seed1_run").string();
  fs::remove_all(out);
  train::VsNetRunOptions run;
  run.raw = r.raw, run.out = out, run.show_progress = false;
  const train::VsNetRunResult res = train::train_vsnet(train::load_vsnet_config(path), run);
  EXPECT_EQ(res.train.stop_reason, "max_steps");
  const SafetensorsFile a = load_safetensors(api_weights()), b = load_safetensors(res.weights);
  EXPECT_NE(a.get("trunk.conv0.weight").to_vector(), b.get("trunk.conv0.weight").to_vector());
  EXPECT_EQ(nlohmann::json::parse(b.metadata.at("training"))["weights"], "final");  // no epoch finished
}

// ------------------------------------------------------------------------------------------- estimator

TEST(VsNetEstimator, LoadsTrainedWeightsAndPredictsAsTheNetwork) {
  const TinyRun& r = tiny_run();
  train::VsnetEstimator est = train::VsnetEstimator::load(api_weights());
  EXPECT_EQ(est.info().model.image_width, 32);
  EXPECT_NEAR(est.info().flange_T_tool.translation().z(), 0.06, 1e-12);
  auto reader = data::RawDatasetReader::open(r.raw);
  const data::TrajectoryRecord t = reader->read(reader->info().split.test[0]);
  ASSERT_GE(t.frames.size(), 2u);
  EXPECT_THROW(est.predict(t.frames[0]), std::logic_error);
  est.set_goal(t.frames.back());
  const deploy::Pose p = est.predict(t.frames[0]);
  EXPECT_NEAR(p.linear().determinant(), 1.0, 1e-9);
  EXPECT_TRUE(p.matrix().allFinite());

  // The same through the network directly.
  nn::VsNet net(est.info().model, 99);
  load_into(load_safetensors(api_weights()), net.state_dict(), true, api_weights());
  NoGradGuard ng;
  const auto a = train::vsnet_downscale(t.frames[0], 32, 24),
             g = train::vsnet_downscale(t.frames.back(), 32, 24);
  const nn::VsNetOutput o =
      net.forward(nn::vsnet_input({a.data()}, 24, 32), nn::vsnet_input({g.data()}, 24, 32));
  const std::vector<double> tt = o.t.to_vector(), qq = o.q.to_vector();
  const deploy::Pose direct = train::vsnet_pose(tt.data(), qq.data(), est.info().model.translation_unit);
  EXPECT_LT(max_abs_diff(direct.matrix(), p.matrix()), 1e-6);

  // Wrong images are refused with the reason.
  std::string m = message_of([&] { est.predict(cv::Mat(100, 100, CV_8UC3)); });
  EXPECT_NE(m.find("640x480"), std::string::npos) << m;
  m = message_of([&] { est.set_goal(cv::Mat(480, 640, CV_8UC1)); });
  EXPECT_NE(m.find("CV_8UC3"), std::string::npos) << m;
}

TEST(VsNetEstimator, RefusesTruncatedCorruptedAndMismatchedFiles) {
  tiny_run();
  const std::string good = api_weights();
  const std::string bytes = wm::testing::read_file(good);
  auto write = [&](const std::string& name, const std::string& content) {
    const std::string p = (dir() / name).string();
    std::ofstream(p, std::ios::binary | std::ios::trunc) << content;
    return p;
  };
  auto refusal = [&](const std::string& path) {
    return message_of([&] { train::VsnetEstimator::load(path); });
  };

  const std::string truncated = write("truncated.safetensors", bytes.substr(0, bytes.size() / 2));
  std::string m = refusal(truncated);
  EXPECT_NE(m.find(truncated), std::string::npos) << m;

  std::string flipped = bytes;
  flipped[flipped.size() - 5] = char(flipped[flipped.size() - 5] ^ 0x40);
  const std::string corrupted = write("corrupted.safetensors", flipped);
  m = refusal(corrupted);
  EXPECT_NE(m.find(corrupted), std::string::npos) << m;
  EXPECT_NE(m.find("corrupted"), std::string::npos) << m;

  EXPECT_NE(refusal((dir() / "missing.safetensors").string()).find("no such file"), std::string::npos);

  // The trainer's checkpoint is another format.
  m = refusal(tiny_run().api_dir + "/best.safetensors");
  EXPECT_NE(m.find("format"), std::string::npos) << m;

  // Metadata that does not fit the tensors: another feature width, another version, a missing tensor.
  SafetensorsFile f = load_safetensors(good);
  {
    auto meta = f.metadata;
    nlohmann::json model = nlohmann::json::parse(meta["model"]);
    model["feature_dim"] = 20;
    meta["model"] = model.dump();
    const std::string p = (dir() / "mismatch.safetensors").string();
    save_safetensors(p, f.tensors, meta);
    m = refusal(p);
    EXPECT_NE(m.find(p), std::string::npos) << m;
    EXPECT_NE(m.find("trunk.proj.weight"), std::string::npos) << m;
  }
  {
    auto meta = f.metadata;
    meta["version"] = "7";
    const std::string p = (dir() / "version.safetensors").string();
    save_safetensors(p, f.tensors, meta);
    m = refusal(p);
    EXPECT_NE(m.find("version 7"), std::string::npos) << m;
  }
  {
    std::vector<NamedTensor> fewer;
    for (const NamedTensor& t : f.tensors)
      if (t.name != "head.fc0.bias") fewer.push_back(t);
    const std::string p = (dir() / "fewer.safetensors").string();
    save_safetensors(p, fewer, f.metadata);
    m = refusal(p);
    EXPECT_NE(m.find("head.fc0.bias"), std::string::npos) << m;
  }
}

// ------------------------------------------------------------------------------------------ the command

TEST(VsNetCli, ConfigErrorsNameTheFileAndTheKey) {
  auto refusal = [&](const std::string& name, const std::string& patch) {
    const std::string p = (dir() / name).string();
    std::ofstream(p) << R"({"base": ")" << kTinyConfig << "\", " << patch << "}";
    const std::string m = message_of([&] { train::load_vsnet_config(p); });
    EXPECT_NE(m.find(p), std::string::npos) << m;
    return m;
  };
  EXPECT_NE(refusal("even.json", R"("model": {"kernels": [4, 3]})").find("model.kernels"), std::string::npos);
  EXPECT_NE(refusal("length.json", R"("model": {"strides": [2]})").find("model.channels"), std::string::npos);
  EXPECT_NE(refusal("pool.json", R"("model": {"pool": [9, 9]})").find("model.pool"), std::string::npos);
  EXPECT_NE(refusal("lambda.json", R"("loss": {"lambda_q": -1})").find("loss.lambda_q"), std::string::npos);
  EXPECT_NE(
      refusal("typo.json", R"("pairs": {"frames_per_trajectroy": 3})").find("pairs.frames_per_trajectroy"),
      std::string::npos);
  const train::VsNetTrainConfig c = train::load_vsnet_config(kTinyConfig);
  EXPECT_EQ(c.model.image_width, 32);
  EXPECT_EQ(c.model.translation_unit, 0.1);  // from the base config
  EXPECT_FALSE(c.identity.contains("out"));
}

TEST(VsNetCli, HelpAndStrictConfig) {
  int code = -1;
  std::string out = wm::testing::run_cli("train-vsnet --help", &code, (dir() / "help.txt").string());
  EXPECT_EQ(code, 0);
  EXPECT_NE(out.find("usage: wmvs train-vsnet"), std::string::npos) << out;
  EXPECT_NE(out.find("vsnet.safetensors"), std::string::npos) << out;
  out = wm::testing::run_cli("--help", &code, (dir() / "help_all.txt").string());
  EXPECT_NE(out.find("train-vsnet"), std::string::npos);

  const std::string bad = (dir() / "bad_key.json").string();
  std::ofstream(bad) << R"({"base": ")" << kTinyConfig << R"(", "model": {"feature_dimm": 8}})";
  out = wm::testing::run_cli(
      "train-vsnet --config " + bad + " --raw nowhere.h5 --out " + (dir() / "x").string(), &code,
      (dir() / "bad.txt").string());
  EXPECT_NE(code, 0);
  EXPECT_NE(out.find("model.feature_dimm"), std::string::npos) << out;
  EXPECT_NE(out.find(bad), std::string::npos) << out;

  const std::string other = (dir() / "other.json").string();
  std::ofstream(other) << R"({"base": ")" << kTinyConfig << R"(", "baseline": "moment"})";
  out = wm::testing::run_cli("train-vsnet --config " + other + " --raw nowhere.h5", &code,
                             (dir() / "other.txt").string());
  EXPECT_NE(code, 0);
  EXPECT_NE(out.find("baseline"), std::string::npos) << out;

  out = wm::testing::run_cli("train-vsnet --config " + kTinyConfig + " --raw " +
                                 (dir() / "nowhere.h5").string() + " --out " + (dir() / "y").string(),
                             &code, (dir() / "noraw.txt").string());
  EXPECT_NE(code, 0);
  EXPECT_NE(out.find("nowhere.h5"), std::string::npos) << out;
}
