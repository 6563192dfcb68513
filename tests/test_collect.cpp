// Data collection on the simulated rig: determinism, interruption and resume, split, config errors.
#include <gtest/gtest.h>

#include "cli_util.h"

#include <cstdlib>
#include <filesystem>
#include <fstream>

#include "data/raw_dataset.h"
#include "train/collect.h"

using namespace wm;
namespace fs = std::filesystem;

namespace {

const std::string kTiny = std::string(WMVS_SOURCE_DIR) + "/configs/collect/tiny.json";

std::string temp_path(const std::string& name) {
  fs::path p = fs::temp_directory_path() / ("wmvs_test_collect_" + name);
  fs::remove(p);
  return p.string();
}

data::DatasetInfo info_for(const train::CollectConfig& cfg) {
  data::DatasetInfo info;
  info.source = "simulator";
  info.config_json = cfg.json;
  info.planned = cfg.trajectories;
  info.frame_rate = cfg.frame_rate;
  info.jpeg_quality = cfg.jpeg_quality;
  info.split = data::make_split(cfg.trajectories, cfg.split_seed);
  return info;
}

bool same_mat(const cv::Mat& a, const cv::Mat& b) {
  return a.size() == b.size() && a.type() == b.type() && cv::norm(a, b, cv::NORM_INF) == 0;
}

void expect_same_trajectory(const data::TrajectoryRecord& a, const data::TrajectoryRecord& b) {
  ASSERT_EQ(a.frames.size(), b.frames.size());
  EXPECT_EQ(a.t, b.t);
  EXPECT_EQ(a.dt, b.dt);
  EXPECT_EQ(a.q, b.q);
  EXPECT_EQ(a.dq, b.dq);
  EXPECT_TRUE(same_mat(a.goal_rgb, b.goal_rgb));
  EXPECT_TRUE(same_mat(a.initial_rgb, b.initial_rgb));
  for (size_t i = 0; i < a.frames.size(); ++i)
    EXPECT_TRUE(same_mat(a.frames[i], b.frames[i])) << "frame " << i;
}

std::string run_cli(const std::string& args, int* code) {
  return wm::testing::run_cli(args, code, temp_path("cli_output.txt"));
}

}  // namespace

TEST(Collect, TrajectoryIsAFunctionOfConfigAndIndex) {
  train::CollectConfig cfg = train::load_collect_config(kTiny);
  deploy::SimRig rig_a(cfg.rig, cfg.nominal_q), rig_b(cfg.rig, cfg.nominal_q);
  data::TrajectoryRecord a = train::collect_trajectory(cfg, rig_a, 3);
  // A rig that already made other trajectories gives the same result.
  train::collect_trajectory(cfg, rig_b, 0);
  data::TrajectoryRecord b = train::collect_trajectory(cfg, rig_b, 3);
  expect_same_trajectory(a, b);
  // The demonstration is logged at 5 Hz, starts at the initial endpoint and ends at the goal.
  ASSERT_GT(a.frames.size(), 5u);
  for (size_t i = 1; i < a.t.size(); ++i) EXPECT_NEAR(a.t[i] - a.t[i - 1], 1.0 / cfg.frame_rate, 1e-9);
  ASSERT_TRUE(a.ground_truth.has_value());
  const data::GroundTruth& gt = *a.ground_truth;
  double start = 0, end = 0;
  for (int j = 0; j < 7; ++j) {
    start = std::max(start, std::abs(a.q.front()[j] - gt.initial_q[j]));
    end = std::max(end, std::abs(a.q.back()[j] - gt.goal_q[j]));
  }
  EXPECT_LT(start, 1e-6);
  EXPECT_LT(end, 0.01) << "the demonstrator must finish at the goal";
  // The goal image shows the tag where the final frames' ground truth puts it.
  EXPECT_NEAR(gt.tag_corners.back()[0], gt.goal_tag_corners[0], 2.0);
}

TEST(Collect, InterruptedRunResumesToTheSameFile) {
  train::CollectConfig cfg = train::load_collect_config(kTiny);
  cfg.trajectories = 5;
  std::string straight = temp_path("straight.h5"), resumed = temp_path("resumed.h5");
  {
    auto w = data::RawDatasetWriter::create(straight, info_for(cfg));
    std::atomic<bool> stop{false};
    train::collect(cfg, *w, stop, nullptr);
    w->close();
  }
  {
    auto w = data::RawDatasetWriter::create(resumed, info_for(cfg));
    std::atomic<bool> stop{false};
    // Interrupt after the second trajectory, as Ctrl-C does.
    train::collect(cfg, *w, stop, [&](int64_t done, int64_t) {
      if (done == 2) stop = true;
    });
    EXPECT_EQ(w->completed(), 2);
    w->close();
  }
  {
    auto partial = data::RawDatasetReader::open(resumed);
    EXPECT_EQ(partial->size(), 2) << "the interrupted file is valid and holds the finished trajectories";
  }
  {
    auto w = data::RawDatasetWriter::resume(resumed);
    std::atomic<bool> stop{false};
    train::collect(cfg, *w, stop, nullptr);
    w->close();
  }
  auto a = data::RawDatasetReader::open(straight), b = data::RawDatasetReader::open(resumed);
  ASSERT_EQ(a->size(), 5);
  ASSERT_EQ(b->size(), 5);
  for (int64_t i = 0; i < 5; ++i) expect_same_trajectory(a->read(i), b->read(i));
  EXPECT_EQ(a->info().split.train, b->info().split.train);
  fs::remove(straight);
  fs::remove(resumed);
}

TEST(Collect, SplitKeepsTrajectoriesWhole) {
  data::Split s = data::make_split(1000, 7);
  EXPECT_EQ(s.train.size(), 700u);
  EXPECT_EQ(s.val.size(), 150u);
  EXPECT_EQ(s.test.size(), 150u);
  std::vector<int> owner(1000, 0);
  for (auto* part : {&s.train, &s.val, &s.test})
    for (int64_t i : *part) ++owner[i];
  for (int c : owner) EXPECT_EQ(c, 1) << "every trajectory in exactly one partition";
}

TEST(Collect, ConfigErrorsNameTheKey) {
  auto write = [](const std::string& name, const std::string& text) {
    std::string p = temp_path(name);
    std::ofstream(p) << text;
    return p;
  };
  auto message = [](const std::string& path) {
    try {
      train::load_collect_config(path);
    } catch (const std::exception& e) {
      return std::string(e.what());
    }
    return std::string();
  };
  const std::string ws =
      R"("workspace": {"nominal_q": [0, 0.5, 0, 1, 0, 0.5, 0], "half_range": [0,0,0,0,0,0,0]})";
  EXPECT_NE(message(write("a.json", "{" + ws + R"(, "trajectoriez": 3})")).find("'trajectoriez'"),
            std::string::npos);
  EXPECT_NE(message(write("b.json", "{" + ws + R"(, "trajectories": "many"})")).find("'trajectories'"),
            std::string::npos);
  EXPECT_NE(message(write("c.json", "{" + ws + R"(, "rig": {"scene": {"camera": {"fx": -5}}}})"))
                .find("rig.scene.camera.fx"),
            std::string::npos);
  EXPECT_NE(message(write("d.json", "{" + ws + R"(, "rig": {"robot": {"tau": 0}}})")).find("rig.robot.tau"),
            std::string::npos);
  EXPECT_NE(message(write("e.json", R"({"workspace": {"nominal_q": [0, 3, 0, 0, 0, 0, 0],
                                                      "half_range": [0,0,0,0,0,0,0]}})"))
                .find("workspace.nominal_q"),
            std::string::npos);
}

TEST(Collect, CliRefusesToOverwriteAndReportsErrors) {
  std::string out = temp_path("existing.h5");
  std::ofstream(out) << "precious";
  int code = 0;
  std::string msg = run_cli("collect --config " + kTiny + " --out " + out, &code);
  EXPECT_NE(code, 0);
  EXPECT_NE(msg.find("already exists"), std::string::npos) << msg;
  std::ifstream in(out);
  std::string content((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  EXPECT_EQ(content, "precious");
  msg = run_cli("collect --config /nonexistent.json --out " + temp_path("x.h5"), &code);
  EXPECT_NE(code, 0);
  EXPECT_NE(msg.find("/nonexistent.json"), std::string::npos) << msg;
  msg = run_cli("--help", &code);
  EXPECT_EQ(code, 0);
  EXPECT_NE(msg.find("collect"), std::string::npos);
  fs::remove(out);
}

TEST(Collect, CtrlCLeavesAValidFileThatResumes) {
  // A real interruption of the command-line tool: SIGINT while it collects.
  std::string out = temp_path("sigint.h5");
  int code = 0;
  std::string msg = run_cli("collect --config " + kTiny + " --out " + out, &code);  // baseline: straight run
  ASSERT_EQ(code, 0) << msg;
  auto straight = data::RawDatasetReader::open(out);
  std::string interrupted = temp_path("sigint_interrupted.h5");
  std::string cmd = "timeout --preserve-status -s INT 0.8 " + std::string(WMVS_CLI) + " collect --config " +
                    kTiny + " --out " + interrupted + " > /dev/null 2>&1";
  int rc = std::system(cmd.c_str());
  int status = WIFEXITED(rc) ? WEXITSTATUS(rc) : -1;
  auto partial = data::RawDatasetReader::open(interrupted);
  if (partial->size() < straight->size()) {
    EXPECT_EQ(status, 130) << "an interrupted collection exits 130";
  } else {
    GTEST_LOG_(INFO) << "the collection finished before the signal; resume is still checked";
  }
  partial.reset();
  msg = run_cli("collect --config " + kTiny + " --out " + interrupted + " --resume", &code);
  ASSERT_EQ(code, 0) << msg;
  auto resumed = data::RawDatasetReader::open(interrupted);
  ASSERT_EQ(resumed->size(), straight->size());
  for (int64_t i = 0; i < straight->size(); ++i) expect_same_trajectory(straight->read(i), resumed->read(i));
  resumed.reset();
  msg = run_cli("data info " + interrupted, &code);
  EXPECT_EQ(code, 0) << msg;
  EXPECT_NE(msg.find("| trajectories | 12 (planned 12) |"), std::string::npos) << msg;
  EXPECT_NE(msg.find("paper test range"), std::string::npos) << msg;
  msg = run_cli("data info /nonexistent.h5", &code);
  EXPECT_NE(code, 0);
  EXPECT_NE(msg.find("/nonexistent.h5"), std::string::npos) << msg;
  fs::remove(out);
  fs::remove(interrupted);
}
