// Closed-loop trials (`wmvs trials`): the external evaluator shares no state with the controller, the trial
// sampler is deterministic and keeps to its ranges, a tiny run writes its report and figures, and bad
// config keys are refused by name.
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <vector>

#include "cli_util.h"
#include "core/autograd.h"
#include "deploy/runtime/frozen_model.h"
#include "runtime_fixture.h"
#include "train/tag_errors.h"
#include "train/trials.h"

namespace fs = std::filesystem;
using namespace wm;
using namespace wm::deploy;

namespace {

fs::path dir() {
  static const fs::path d = [] {
    fs::path p = fs::temp_directory_path() / "wmvs_test_trials";
    fs::remove_all(p);
    fs::create_directories(p);
    return p;
  }();
  return d;
}

std::string tiny_config() { return std::string(WMVS_SOURCE_DIR) + "/configs/eval/tiny.json"; }

// The trials only need the runtime to run, not to servo well.
const wm::testing::RuntimeModelFixture& fixture() {
  static const wm::testing::RuntimeModelFixture f((dir() / "model.wmvs").string());
  return f;
}

bool same_bits(const JointVector& a, const JointVector& b) {
  return std::memcmp(a.data(), b.data(), sizeof a) == 0;
}

}  // namespace

TEST(TrialEvaluator, SharesNoStateWithTheController) {
  train::TrialsConfig cfg = train::load_trials_config(tiny_config());
  cfg.max_duration_s = 1.6;  // 8 control cycles: far below both supervisor thresholds
  const FrozenModel model(fixture().path);
  const std::vector<train::TrialPair> pairs = train::sample_trial_pairs(cfg.sampler, cfg.rig, 1);
  std::atomic<bool> interrupt{false};
  const train::TrialResult plain = train::run_trial(cfg, model, pairs[0], interrupt);
  train::TrialHooks tampered;
  tampered.detection = [](std::optional<TagDetection>& d) {
    if (d)
      for (cv::Point2d& c : d->corners) c.x += 50;
  };
  const train::TrialResult shifted = train::run_trial(cfg, model, pairs[0], interrupt, tampered);

  ASSERT_GE(plain.commands.size(), 3u) << plain.end << ": " << plain.reason;
  ASSERT_EQ(plain.commands.size(), shifted.commands.size());
  EXPECT_EQ(plain.end, shifted.end);
  int differing = 0;
  for (size_t k = 0; k < plain.commands.size(); ++k) {
    EXPECT_TRUE(same_bits(plain.commands[k], shifted.commands[k])) << "cycle " << k;
    EXPECT_EQ(plain.series.learned_error[k], shifted.series.learned_error[k]) << "cycle " << k;
    const double a = plain.series.corner_rmse_px[k], b = shifted.series.corner_rmse_px[k];
    if (std::isfinite(a) && std::isfinite(b) && std::abs(a - b) > 1.0) ++differing;
  }
  // The controller did act (the comparison is not between two idle arms).
  double largest = 0;
  for (const JointVector& c : plain.commands)
    for (double v : c) largest = std::max(largest, std::abs(v));
  EXPECT_GT(largest, 0.0);
  // The evaluator did see the tampered corners: its E_corner differs on every frame with a detection.
  EXPECT_GE(differing, int(plain.commands.size()) - 1);
  ASSERT_TRUE(plain.initial_corners && plain.goal_corners);
  EXPECT_NEAR(plain.series.corner_rmse_px[0],
              train::corner_rmse_px(*plain.initial_corners, *plain.goal_corners), 1e-9);
}

TEST(TrialSampler, DeterministicAndInsideTheConfiguredRanges) {
  const train::TrialsConfig cfg = train::load_trials_config(tiny_config());
  const auto a = train::sample_trial_pairs(cfg.sampler, cfg.rig, 3);
  const auto b = train::sample_trial_pairs(cfg.sampler, cfg.rig, 3);
  ASSERT_EQ(a.size(), 3u);
  const SimRig rig(train::sampling_rig_config(cfg.rig), cfg.sampler.workspace.nominal_q);
  const TagDetector detector(cfg.rig.scene.intrinsics, cfg.rig.scene.tag_size);
  for (size_t k = 0; k < a.size(); ++k) {
    EXPECT_EQ(a[k].index, int64_t(k));
    EXPECT_TRUE(a[k].start == b[k].start && a[k].goal == b[k].goal) << "pair " << k;
    EXPECT_EQ(a[k].goal_seed, b[k].goal_seed);
    EXPECT_EQ(a[k].start_seed, b[k].start_seed);
    EXPECT_FALSE(a[k].start == a[(k + 1) % a.size()].start);
    // Independently re-measured: inside the safe region, tag detected at both ends, all three ranges met.
    EXPECT_TRUE(train::pair_within_limits({a[k].start, a[k].goal}, cfg.sampler.workspace));
    for (int j = 0; j < kJoints; ++j) {
      EXPECT_LE(std::abs(a[k].start[size_t(j)] - cfg.sampler.workspace.nominal_q[size_t(j)]),
                cfg.sampler.workspace.half_range[size_t(j)] + 1e-12);
      EXPECT_LE(std::abs(a[k].goal[size_t(j)] - cfg.sampler.workspace.nominal_q[size_t(j)]),
                cfg.sampler.workspace.half_range[size_t(j)] + 1e-12);
    }
    const auto ds = train::detect_tag_at(rig, detector, a[k].start, a[k].start_seed);
    const auto dg = train::detect_tag_at(rig, detector, a[k].goal, a[k].goal_seed);
    ASSERT_TRUE(ds && dg) << "pair " << k;
    const double rmse = train::corner_rmse_px(ds->corners, dg->corners);
    EXPECT_NEAR(rmse, a[k].corner_rmse_px, 1e-9);
    EXPECT_TRUE(cfg.sampler.corner_rmse_px.contains(rmse)) << rmse;
    const train::TcpError tcp = train::tcp_error(rig.kinematics(), a[k].start, a[k].goal);
    EXPECT_TRUE(cfg.sampler.translation_mm.contains(tcp.translation_mm)) << tcp.translation_mm;
    EXPECT_TRUE(cfg.sampler.rotation_deg.contains(tcp.rotation_deg)) << tcp.rotation_deg;
  }
  // Another seed, other pairs.
  train::TrialSamplerConfig other = cfg.sampler;
  other.seed += 1;
  EXPECT_FALSE(train::sample_trial_pairs(other, cfg.rig, 1)[0].start == a[0].start);
  // Unreachable ranges fail with a message naming them and what was reached.
  train::TrialSamplerConfig impossible = cfg.sampler;
  impossible.corner_rmse_px = {900, 1000};
  impossible.max_attempts = 3000;
  try {
    train::sample_trial_pairs(impossible, cfg.rig, 1);
    ADD_FAILURE() << "unreachable ranges accepted";
  } catch (const std::runtime_error& e) {
    const std::string m = e.what();
    EXPECT_NE(m.find("[900, 1000] px"), std::string::npos) << m;
    EXPECT_NE(m.find("[300, 400] mm"), std::string::npos) << m;
    EXPECT_NE(m.find("Closest pair"), std::string::npos) << m;
    EXPECT_NE(m.find("sampler.corner_rmse_px"), std::string::npos) << m;
  }
}

TEST(TrialsCli, TinyRunWritesTheReportLogsAndFigures) {
  const fs::path out = dir() / "tiny_run";
  const std::string cap = (dir() / "tiny_run.txt").string();
  int code = -1;
  std::string text = wm::testing::run_cli("trials --help", &code, cap);
  EXPECT_EQ(code, 0);
  EXPECT_NE(text.find("trials-table"), std::string::npos);
  text = wm::testing::run_cli("trials --config " + tiny_config() + " --model " + fixture().path + " --out " +
                                  out.string() + " --method TinyNet",
                              &code, cap);
  ASSERT_EQ(code, 0) << text;
  for (const char* f : {"report.md", "report.json", "trials/0.jsonl", "trials/1.jsonl", "corner_rmse.png",
                        "consistency.png", "tcp_translation.png", "best_frame_0.png", "best_frame_1.png"})
    EXPECT_TRUE(fs::exists(out / f)) << f << "\n" << text;
  const std::string md = wm::testing::read_file((out / "report.md").string());
  EXPECT_NE(md.find("| TinyNet |"), std::string::npos) << md;
  EXPECT_NE(md.find("| paper: WM-VS (Ours) | 100.00% | 83.33% | 10.20 ± 2.30"), std::string::npos) << md;
  const nlohmann::json report = nlohmann::json::parse(wm::testing::read_file((out / "report.json").string()));
  EXPECT_EQ(report["method"], "TinyNet");
  EXPECT_EQ(report["completed"], 2);
  EXPECT_EQ(report["aggregate"]["trials"], 2);
  ASSERT_EQ(report["trials"].size(), 2u);
  EXPECT_EQ(report["config"]["trials"], 2);
  // The per-cycle log: one line per control cycle, then the summary.
  std::ifstream log(out / "trials" / "0.jsonl");
  std::string line;
  int cycles = 0;
  nlohmann::json last;
  std::vector<nlohmann::json> with_corners;
  while (std::getline(log, line)) {
    last = nlohmann::json::parse(line);
    if (!last.contains("summary")) {
      ++cycles;
      for (const char* k : {"t", "e_corner", "e_tag", "translation_mm", "rotation_deg", "d_hat", "e_hat",
                            "corners", "reliable"})
        EXPECT_TRUE(last.contains(k)) << k << ": " << line;
      EXPECT_EQ(last["corners"].is_null(), last["e_corner"].is_null()) << line;
      if (last["e_corner"].is_number()) with_corners.push_back(last);
      // d(ê) is the RMS of the logged ê.
      if (last["d_hat"].is_number()) {
        ASSERT_TRUE(last["e_hat"].is_array() && last["e_hat"].size() == 4) << line;
        double sq = 0;
        for (const auto& c : last["e_hat"]) sq += double(c) * double(c);
        EXPECT_NEAR(double(last["d_hat"]), std::sqrt(sq / 4), 1e-5 * (1 + double(last["d_hat"]))) << line;
      }
    }
  }
  ASSERT_TRUE(last.contains("summary"));
  EXPECT_EQ(last["summary"]["cycles"], cycles);
  // The logged corners are the ones E_corner was measured on, against the summary's goal corners.
  ASSERT_FALSE(with_corners.empty());
  const nlohmann::json& goal = last["summary"]["goal_corners"];
  ASSERT_TRUE(goal.is_array() && goal.size() == 4);
  for (const nlohmann::json& f : with_corners) {
    ASSERT_EQ(f["corners"].size(), 4u);
    double sq = 0;
    for (int i = 0; i < 4; ++i)
      for (int a = 0; a < 2; ++a) sq += std::pow(double(f["corners"][i][a]) - double(goal[i][a]), 2);
    EXPECT_NEAR(std::sqrt(sq / 4), double(f["e_corner"]), 1e-9 * (1 + double(f["e_corner"])));
  }
  EXPECT_TRUE(last["summary"]["metrics"].is_object());
  EXPECT_GE(cycles, 5);
  // The same trials one at a time (tiny.json runs 2 workers): identical per-cycle logs.
  {
    nlohmann::json c = nlohmann::json::parse(wm::testing::read_file(tiny_config()));
    c["workers"] = 1;
    const std::string serial = (dir() / "tiny_serial.json").string();
    std::ofstream(serial) << c.dump();
    const fs::path out1 = dir() / "tiny_serial";
    text = wm::testing::run_cli(
        "trials --config " + serial + " --model " + fixture().path + " --out " + out1.string(), &code, cap);
    ASSERT_EQ(code, 0) << text;
    for (const char* f : {"trials/0.jsonl", "trials/1.jsonl"}) {
      auto cycles_of = [&](const fs::path& p) {
        std::ifstream in(p);
        std::string all, l;
        while (std::getline(in, l))
          if (l.find("\"summary\"") == std::string::npos) all += l + "\n";
        return all;
      };
      const std::string a = cycles_of(out / f), b = cycles_of(out1 / f);
      EXPECT_FALSE(a.empty());
      EXPECT_EQ(a, b) << f << " differs between 2 workers and 1";
    }
  }
  // Two runs merged into one Table II.
  const std::string table = (dir() / "table.md").string();
  text = wm::testing::run_cli("trials-table --out " + table + " " + (out / "report.json").string() + " " +
                                  (out / "report.json").string(),
                              &code, cap);
  ASSERT_EQ(code, 0) << text;
  const std::string merged = wm::testing::read_file(table);
  EXPECT_NE(merged.find("| TinyNet |"), std::string::npos) << merged;
  EXPECT_NE(merged.find("paper: WM-VS (BC-only)"), std::string::npos) << merged;
}

TEST(TrialsConfig, BadKeysAreRefusedByName) {
  const nlohmann::json base = nlohmann::json::parse(wm::testing::read_file(tiny_config()));
  auto refusal = [&](const std::function<void(nlohmann::json&)>& edit) {
    nlohmann::json j = base;
    edit(j);
    try {
      train::parse_trials_config(j.dump(), "bad.json");
    } catch (const std::exception& e) {
      return std::string(e.what());
    }
    return std::string("accepted");
  };
  EXPECT_NE(refusal([](nlohmann::json& j) { j["trails"] = 3; }).find("trails"), std::string::npos);
  EXPECT_NE(refusal([](nlohmann::json& j) {
              j["sampler"]["corner_rmse"] = {1, 2};
            }).find("sampler.corner_rmse"),
            std::string::npos);
  EXPECT_NE(refusal([](nlohmann::json& j) {
              j["sampler"]["rotation_deg"] = {61, 19};
            }).find("sampler.rotation_deg"),
            std::string::npos);
  EXPECT_NE(refusal([](nlohmann::json& j) { j["servo"]["max_duration_s"] = 5; }).find("servo.max_duration_s"),
            std::string::npos);
  EXPECT_NE(refusal([](nlohmann::json& j) {
              j["rig"]["scene"]["target"]["type"] = "cube";
            }).find("rig.scene.target"),
            std::string::npos);
  EXPECT_NE(refusal([](nlohmann::json& j) { j["supervisor"]["stall"] = 5; }).find("supervisor.stall"),
            std::string::npos);
  EXPECT_EQ(refusal([](nlohmann::json&) {}), "accepted");
  // The command line says which key, and fails.
  const std::string bad = (dir() / "bad.json").string();
  nlohmann::json j = base;
  j["figures"]["best_frame"] = 1;
  std::ofstream(bad) << j.dump();
  int code = -1;
  const std::string text =
      wm::testing::run_cli("trials --config " + bad + " --sample-only", &code, (dir() / "bad.txt").string());
  EXPECT_EQ(code, 1);
  EXPECT_NE(text.find("figures.best_frame"), std::string::npos) << text;
}
