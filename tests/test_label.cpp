// Offline labeling end to end on the tiny simulated preset: file layout (also read back with h5py),
// interruption and resume, σ and the channel map depending on the training split only, errors.
#include <gtest/gtest.h>

#include "cli_util.h"

#include <atomic>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <numbers>

#include <opencv2/core.hpp>

#include "data/label_eval.h"
#include "data/labeler.h"
#include "train/collect.h"

using namespace wm;
namespace fs = std::filesystem;

namespace {

const std::string kSource = WMVS_SOURCE_DIR;

fs::path dir() {
  static const fs::path d = [] {
    fs::path p = fs::temp_directory_path() / "wmvs_test_label";
    fs::remove_all(p);
    fs::create_directories(p);
    return p;
  }();
  return d;
}

std::string run_cli(const std::string& args, int* code) {
  return wm::testing::run_cli(args, code, (dir() / "cli_output.txt").string());
}

// The tiny raw dataset, collected once.
const std::string& raw_path() {
  static const std::string p = [] {
    const std::string path = (dir() / "raw.h5").string();
    const train::CollectConfig cfg = train::load_collect_config(kSource + "/configs/collect/tiny.json");
    data::DatasetInfo info;
    info.source = "simulator";
    info.config_json = cfg.json;
    info.planned = cfg.trajectories;
    info.frame_rate = cfg.frame_rate;
    info.jpeg_quality = cfg.jpeg_quality;
    info.split = data::make_split(cfg.trajectories, cfg.split_seed);
    auto w = data::RawDatasetWriter::create(path, info);
    std::atomic<bool> stop{false};
    train::collect(cfg, *w, stop, {});
    w->close();
    return path;
  }();
  return p;
}

const std::string kConfig = kSource + "/configs/label/tiny.json";

// A straight CLI run, shared by the tests that compare against it.
const std::string& labeled_path() {
  static const std::string p = [] {
    const std::string out = (dir() / "features.h5").string();
    int code = 0;
    const std::string log =
        run_cli("label --config " + kConfig + " --raw " + raw_path() + " --out " + out, &code);
    EXPECT_EQ(code, 0) << log;
    return out;
  }();
  return p;
}

void expect_same_features(const data::FeatureDatasetReader& a, const data::FeatureDatasetReader& b,
                          int64_t index) {
  const data::FeatureTrajectory x = a.read(index), y = b.read(index);
  EXPECT_EQ(x.frames, y.frames);
  EXPECT_EQ(x.inputs, y.inputs) << "trajectory " << index;
  EXPECT_EQ(x.goal_input, y.goal_input);
  EXPECT_EQ(x.e, y.e) << "trajectory " << index;
  EXPECT_EQ(x.valid, y.valid);
  EXPECT_EQ(x.warp, y.warp);
}

}  // namespace

TEST(Label, WritesTheDocumentedLayout) {
  auto f = data::FeatureDatasetReader::open(labeled_path());
  auto raw = data::RawDatasetReader::open(raw_path());
  const data::FeatureInfo& info = f->info();
  ASSERT_EQ(f->size(), raw->size());
  EXPECT_TRUE(info.has_sigma);
  for (double s : info.sigma) EXPECT_GT(s, 0.0);
  EXPECT_EQ(info.backbone_dim, 130);
  EXPECT_NE(info.backbone.find("oriented_gradients"), std::string::npos);
  EXPECT_EQ(info.channel_map.components.size(), size_t(32 * 130));
  EXPECT_EQ(info.split.train, raw->info().split.train);
  int64_t frames = 0, valid = 0;
  for (int64_t i = 0; i < f->size(); ++i) {
    const data::FeatureTrajectory t = f->read(i);
    ASSERT_EQ(t.frames, raw->frame_count(i));
    ASSERT_EQ(t.inputs.size(), size_t(t.frames) * 33 * 1024);
    frames += t.frames;
    for (uint8_t v : t.valid) valid += v;
    for (int64_t k = 0; k < t.frames; ++k) {
      if (!t.valid[size_t(k)]) {
        EXPECT_EQ(t.e[size_t(k)], (std::array<double, 4>{0, 0, 0, 0}));
      }
    }
  }
  // The rendered target is in view on almost every frame of this preset; most labels must be valid.
  EXPECT_GT(double(valid) / double(frames), 0.7) << valid << " of " << frames;
  if (std::system("/usr/bin/python3 -c 'import h5py' >/dev/null 2>&1") != 0)
    GTEST_SKIP()
        << "python3 h5py is not installed (scripts/test.sh installs python3-h5py); layout not cross-checked";
  EXPECT_EQ(std::system(("/usr/bin/python3 " + kSource + "/tests/h5py_features_check.py '" + labeled_path() +
                         "' " + std::to_string(raw->size()))
                            .c_str()),
            0);
}

TEST(Label, InterruptedRunResumesToTheSameFile) {
  const data::LabelConfig cfg = data::load_label_config(kConfig);
  const std::string out = (dir() / "resumed.h5").string();
  std::atomic<bool> stop{false};
  const bool complete =
      data::label_dataset(cfg, raw_path(), out, false, stop, [&](const data::LabelProgress& p) {
        if (p.done >= 5) stop.store(true);
      });
  EXPECT_FALSE(complete);
  {
    auto partial = data::FeatureDatasetReader::open(out);
    EXPECT_GE(partial->size(), 5);
    EXPECT_LT(partial->size(), 12);
    EXPECT_FALSE(partial->info().has_sigma);  // σ waits for the last trajectory
  }
  stop.store(false);
  EXPECT_TRUE(data::label_dataset(cfg, raw_path(), out, true, stop, {}));
  auto a = data::FeatureDatasetReader::open(out), b = data::FeatureDatasetReader::open(labeled_path());
  ASSERT_EQ(a->size(), b->size());
  for (int64_t i = 0; i < a->size(); ++i) expect_same_features(*a, *b, i);
  EXPECT_EQ(a->info().sigma, b->info().sigma);
  EXPECT_EQ(a->info().channel_map.components, b->info().channel_map.components);
}

TEST(Label, SigmaAndChannelMapComeFromTheTrainingSplitOnly) {
  // Two copies of the raw file, written through the same encoder, one with its validation and test
  // trajectories mirrored: σ and the channel map must be identical, while those trajectories' labels differ.
  auto raw = data::RawDatasetReader::open(raw_path());
  auto copy = [&](const std::string& path, bool mirror_held_out) {
    auto w = data::RawDatasetWriter::create(path, raw->info());
    const auto& tr = raw->info().split.train;
    for (int64_t i = 0; i < raw->size(); ++i) {
      data::TrajectoryRecord r = raw->read(i, true);
      if (mirror_held_out && std::find(tr.begin(), tr.end(), i) == tr.end()) {
        cv::flip(r.goal_rgb, r.goal_rgb, 1);
        cv::flip(r.initial_rgb, r.initial_rgb, 1);
        for (auto& f : r.frames) cv::flip(f, f, 1);
        cv::flip(r.ground_truth->goal_mask, r.ground_truth->goal_mask, 1);
      }
      w->append(r);
    }
    w->close();
  };
  const std::string same = (dir() / "raw_same.h5").string(), changed = (dir() / "raw_changed.h5").string();
  copy(same, false);
  copy(changed, true);
  const data::LabelConfig cfg = data::load_label_config(kConfig);
  const std::string out_same = (dir() / "features_same.h5").string(),
                    out_changed = (dir() / "features_changed.h5").string();
  std::atomic<bool> stop{false};
  ASSERT_TRUE(data::label_dataset(cfg, same, out_same, false, stop, {}));
  ASSERT_TRUE(data::label_dataset(cfg, changed, out_changed, false, stop, {}));
  auto a = data::FeatureDatasetReader::open(out_changed), b = data::FeatureDatasetReader::open(out_same);
  EXPECT_EQ(a->info().channel_map.mean, b->info().channel_map.mean);
  EXPECT_EQ(a->info().channel_map.components, b->info().channel_map.components);
  EXPECT_EQ(a->info().sigma, b->info().sigma);
  EXPECT_EQ(a->info().sigma_frames, b->info().sigma_frames);
  const int64_t held_out =
      raw->info().split.val.empty() ? raw->info().split.test[0] : raw->info().split.val[0];
  EXPECT_NE(a->read(held_out).inputs, b->read(held_out).inputs);  // the change did reach the labels
}

TEST(Label, BadInputGetsAClearErrorAndLeavesOutputsAlone) {
  const fs::path cfg = dir() / "bad.json";
  std::ofstream(cfg) << R"({"backbone": {"type": "oriented_gradients", "celll": 10}})";
  try {
    data::load_label_config(cfg.string());
    ADD_FAILURE() << "unknown key accepted";
  } catch (const std::exception& e) {
    EXPECT_NE(std::string(e.what()).find("celll"), std::string::npos) << e.what();
  }
  std::ofstream(cfg) << R"({"backbone": {"type": "dinov2_vits14", "weights": "/nonexistent.safetensors"}})";
  int code = 0;
  std::string log = run_cli(
      "label --config " + cfg.string() + " --raw " + raw_path() + " --out " + (dir() / "never.h5").string(),
      &code);
  EXPECT_EQ(code, 1);
  EXPECT_NE(log.find("/nonexistent.safetensors"), std::string::npos) << log;
  EXPECT_FALSE(fs::exists(dir() / "never.h5"));
  // An existing output is refused and left as it was.
  const auto before = fs::file_size(labeled_path());
  log = run_cli("label --config " + kConfig + " --raw " + raw_path() + " --out " + labeled_path(), &code);
  EXPECT_EQ(code, 1);
  EXPECT_NE(log.find("already exists"), std::string::npos) << log;
  EXPECT_EQ(fs::file_size(labeled_path()), before);
  log = run_cli("label --config " + kConfig + " --raw " + raw_path() + " --out " +
                    (dir() / "missing.h5").string() + " --resume",
                &code);
  EXPECT_EQ(code, 1);
  EXPECT_NE(log.find("does not exist"), std::string::npos) << log;
  // A truncated feature file names itself.
  const fs::path cut = dir() / "truncated.h5";
  fs::copy_file(labeled_path(), cut, fs::copy_options::overwrite_existing);
  fs::resize_file(cut, fs::file_size(cut) / 3);
  try {
    auto r = data::FeatureDatasetReader::open(cut.string());
    for (int64_t i = 0; i < r->size(); ++i) r->read(i);
    ADD_FAILURE() << "truncated file read without error";
  } catch (const std::exception& e) {
    EXPECT_NE(std::string(e.what()).find(cut.string()), std::string::npos) << e.what();
  }
  // A raw file is not a feature file.
  EXPECT_THROW(data::FeatureDatasetReader::open(raw_path()), std::runtime_error);
}

TEST(Label, EvalCommandReportsAccuracyAgainstGroundTruth) {
  int code = 0;
  const std::string json = (dir() / "accuracy.json").string();
  const std::string log =
      run_cli("label eval --features " + labeled_path() + " --raw " + raw_path() + " --json " + json, &code);
  EXPECT_EQ(code, 0) << log;
  EXPECT_NE(log.find("| all |"), std::string::npos) << log;
  EXPECT_NE(log.find("Spearman"), std::string::npos) << log;
  EXPECT_TRUE(fs::exists(json));
  // The metrics themselves: a perfect label set would give zero error; these must at least be sane.
  auto f = data::FeatureDatasetReader::open(labeled_path());
  auto raw = data::RawDatasetReader::open(raw_path());
  std::vector<int64_t> all(size_t(f->size()));
  for (int64_t i = 0; i < f->size(); ++i) all[size_t(i)] = i;
  const data::LabelAccuracy a = data::evaluate_labels(*f, *raw, all);
  EXPECT_EQ(a.trajectories, f->size());
  EXPECT_GT(a.frames_in_view, 0);
  EXPECT_LT(a.median_abs_error[0], 0.01);
  EXPECT_LT(a.median_abs_error[3], 2.0);
  EXPECT_GT(a.mean_iou, 0.5);
  EXPECT_NEAR(data::spearman({1, 2, 3, 4}, {10, 20, 30, 45}), 1.0, 1e-12);
  EXPECT_NEAR(data::spearman({1, 2, 3, 4}, {4, 3, 2, 1}), -1.0, 1e-12);
}

// A trajectory whose tracker locked a quarter turn off for its first frames, then half a turn off, with an
// invalid frame between and a true rotation that crosses ±π near the end: unwrapping restores the true
// sequence, leaves the invalid frame alone, and changes nothing in a sequence without locks.
TEST(Label, QuarterTurnLocksAreUnwrappedFromTheLastFrame) {
  const double pi = std::numbers::pi;
  std::vector<double> truth;
  for (int t = 0; t < 30; ++t)
    truth.push_back(std::remainder(2.6 + 0.04 * t, 2 * pi));  // crosses π at t ≈ 14
  std::vector<std::array<double, 4>> e(truth.size());
  std::vector<uint8_t> valid(truth.size(), 1);
  for (size_t t = 0; t < truth.size(); ++t) {
    const double lock = t < 6 ? pi / 2 : (t < 11 ? pi : 0.0);
    e[t] = {0.1 * double(t), -0.2, 0.05, std::remainder(truth[t] + lock, 2 * pi)};
  }
  valid[8] = 0;
  e[8] = {0, 0, 0, 0};
  const std::vector<std::array<double, 4>> clean = [&] {
    std::vector<std::array<double, 4>> c = e;
    for (size_t t = 0; t < c.size(); ++t) c[t][3] = truth[t];
    c[8] = {0, 0, 0, 0};
    return c;
  }();
  data::unwrap_quarter_turns(e, valid);
  for (size_t t = 0; t < e.size(); ++t) {
    if (t == 8) {
      EXPECT_EQ(e[t][3], 0.0) << "invalid frames stay as they are";
      continue;
    }
    EXPECT_NEAR(std::remainder(e[t][3] - truth[t], 2 * pi), 0.0, 1e-12) << "frame " << t;
    EXPECT_LE(std::abs(e[t][3]), pi + 1e-12) << "wrapped, frame " << t;
    EXPECT_EQ(e[t][0], 0.1 * double(t)) << "only Δθ changes";
  }
  std::vector<std::array<double, 4>> unchanged = clean;
  data::unwrap_quarter_turns(unchanged, valid);
  for (size_t t = 0; t < clean.size(); ++t) EXPECT_EQ(unchanged[t][3], clean[t][3]) << "frame " << t;
  std::vector<uint8_t> short_valid(3, 1);
  EXPECT_THROW(data::unwrap_quarter_turns(unchanged, short_valid), std::invalid_argument);
  // Off in the default label config, on in the shipped variant that differs from it only there.
  const std::string root = kSource + "/configs/label/";
  const data::LabelConfig plain = data::load_label_config(root + "default.json");
  const data::LabelConfig unwrapped = data::load_label_config(root + "unwrap_quarter_turns.json");
  EXPECT_FALSE(plain.unwrap_quarter_turns);
  EXPECT_TRUE(unwrapped.unwrap_quarter_turns);
  EXPECT_EQ(unwrapped.backbone.orientation_weight, plain.backbone.orientation_weight);
}
