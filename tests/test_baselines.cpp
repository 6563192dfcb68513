// The paper's baselines in the closed-loop harness (SPEC §9): each converges on easy trials (a small initial
// displacement) through the same trial code, servo loop, limits and evaluator as WM-VS, so a failure in the
// full table is the method's, not a wiring bug. VSNet-E2H's controller is checked with a perfect
// relative-pose estimator in place of the network (a test-only oracle reading the simulator's joints), which
// isolates the SE(3) step, its bounds and the joint mapping from the network's accuracy. Baseline configs
// are parsed strictly, and a method only gets depth when it asks for it.
#include <gtest/gtest.h>

#include <cmath>
#include <string>

#include <filesystem>

#include <nlohmann/json.hpp>

#include "cli_util.h"
#include "deploy/baselines/relative_pose_controller.h"
#include "deploy/runtime/servo_loop.h"
#include "deploy/sim/sim_rig.h"
#include "train/baseline_methods.h"
#include "train/trials.h"

using namespace wm;
using namespace wm::deploy;

namespace {

std::string source(const std::string& rel) { return std::string(WMVS_SOURCE_DIR) + "/" + rel; }

const JointVector kNominal = {-0.0832, 0.564, 0.1587, 1.0457, 0.9372, -0.0634, 0.5498};

train::TrialsConfig easy_config() {
  train::TrialsConfig cfg = train::load_trials_config(source("configs/eval/default.json"));
  cfg.max_duration_s = 60;  // as the default trial set
  cfg.workers = 1;
  return cfg;
}

// Small displacements of a few joints around the workspace centre: 4–5 cm and a few degrees at the tool,
// E_corner about 50 px (the default trial set starts 30–40 cm and 19–61° away).
std::vector<train::TrialPair> easy_pairs() {
  const std::vector<JointVector> offsets = {{0.128, -0.096, 0.0, 0.16, 0.0, -0.128, 0.16},
                                            {-0.16, 0.064, 0.096, -0.096, 0.128, 0.096, -0.192}};
  std::vector<train::TrialPair> pairs;
  for (size_t k = 0; k < offsets.size(); ++k) {
    train::TrialPair p;
    p.index = int64_t(k);
    p.goal = kNominal;
    for (int j = 0; j < kJoints; ++j) p.start[size_t(j)] = kNominal[size_t(j)] + offsets[k][size_t(j)];
    p.start_seed = 100 + k, p.goal_seed = 200 + k;
    pairs.push_back(p);
  }
  return pairs;
}

void expect_converges(const std::string& config, const std::string& board_print = "plain") {
  const train::BaselineConfig b = train::load_baseline_config(source(config));
  const std::unique_ptr<train::TrialMethod> method = train::make_baseline_method(b);
  train::TrialsConfig cfg = easy_config();
  cfg.rig.scene.board_print = board_print;
  std::atomic<bool> interrupt{false};
  for (const train::TrialPair& pair : easy_pairs()) {
    const train::TrialResult r = train::run_trial(cfg, *method, pair, interrupt);
    ASSERT_TRUE(r.metrics) << config << " trial " << pair.index << ": " << r.end << " " << r.reason << " "
                           << r.metrics_error;
    EXPECT_FALSE(r.safety_stop) << config << " trial " << pair.index << ": " << r.end << " " << r.reason;
    EXPECT_GT(r.metrics->initial_rmse_px, 20.0) << "the easy pair must still need servoing";
    EXPECT_TRUE(r.metrics->converged)
        << config << " trial " << pair.index << ": E_corner " << r.metrics->initial_rmse_px << " → best "
        << r.metrics->best_rmse_px << " px, end " << r.end;
    // A baseline has no learned error: progress consistency stays the learned controller's.
    for (double d : r.series.learned_error) EXPECT_TRUE(std::isnan(d));
  }
}

}  // namespace

TEST(Baselines, MomentVsConvergesOnEasyTrials) { expect_converges("configs/baselines/moment_vs.json"); }

TEST(Baselines, PointIbvsConvergesOnEasyTrials) { expect_converges("configs/baselines/ibvs.json"); }

// Dense descriptors need texture to match: on the default plain white board only the tag and the board's
// outline are distinctive and the correspondences are mostly wrong (the full table shows what that does), so
// the wiring is checked on a printed board.
TEST(Baselines, VitVsConvergesOnEasyTrialsOnAPrintedBoard) {
  expect_converges("configs/baselines/vit_vs.json", "textured");
}

namespace {

// TEST ONLY: the exact relative pose from the simulator's true joints, standing in for the network.
class OracleEstimator final : public RelativePoseEstimator {
 public:
  OracleEstimator(SimRig& rig, const JointVector& goal)
      : rig_(rig), goal_tool_(rig.kinematics().tool(goal)) {}
  std::optional<Pose> estimate(const Frame&) override {
    return rig_.kinematics().tool(rig_.sim_robot().read_state().q).inverse() * goal_tool_;
  }

 private:
  SimRig& rig_;
  Pose goal_tool_;
};

}  // namespace

TEST(Baselines, RelativePoseControllerConvergesWithAPerfectEstimate) {
  const train::TrialsConfig cfg = easy_config();
  const train::BaselineConfig b = train::load_baseline_config(source("configs/baselines/vsnet_servo.json"));
  for (const train::TrialPair& pair : easy_pairs()) {
    SimRig rig(cfg.rig, pair.start);
    EyeToHandMapping mapping(rig.kinematics(), cfg.rig.scene.camera_pose(), b.damping);
    OracleEstimator oracle(rig, pair.goal);
    RelativePoseControlConfig pose = b.pose;
    pose.bounds = b.bounds;
    RelativePoseController controller("VSNet-E2H", oracle, mapping, pose);
    ServoConfig servo = cfg.servo;
    servo.max_duration_s = 20;
    ServoLoop loop(servo, controller, rig.camera(), rig.robot(), rig.clock());
    const Pose goal = rig.kinematics().tool(pair.goal);
    auto error_mm = [&] {
      return 1000 * (rig.kinematics().tool(rig.sim_robot().read_state().q).translation() - goal.translation())
                        .norm();
    };
    const double initial = error_mm();
    std::atomic<bool> interrupt{false};
    const ServoOutcome out = loop.run(interrupt);
    EXPECT_EQ(out.cause, StopCause::kDuration) << out.reason;
    const Eigen::AngleAxisd rot(rig.kinematics().tool(rig.sim_robot().read_state().q).linear().transpose() *
                                goal.linear());
    EXPECT_GT(initial, 20.0);
    EXPECT_LT(error_mm(), 1.0) << "from " << initial << " mm";
    EXPECT_LT(std::abs(rot.angle()) * 180 / 3.14159265358979323846, 0.2);
  }
}

TEST(Baselines, OnlyTheDepthMethodGetsDepth) {
  const train::TrialsConfig cfg = easy_config();
  const train::TrialPair pair = easy_pairs()[0];
  for (const char* config : {"configs/baselines/ibvs.json", "configs/baselines/vit_vs.json"}) {
    const train::BaselineConfig b = train::load_baseline_config(source(config));
    SimRig rig(cfg.rig, pair.goal);
    const cv::Mat goal = train::render_trial_goal(rig, pair);
    const auto controller = train::make_baseline_controller(b, cfg.rig.scene, rig.kinematics(), goal);
    EXPECT_EQ(controller->needs_depth(), b.method == "vit-vs") << config;
    rig.set_depth_sensor(controller->needs_depth());
    Frame frame;
    ASSERT_TRUE(rig.camera().grab(frame));
    EXPECT_EQ(frame.depth.empty(), b.method != "vit-vs") << config;
  }
}

TEST(Baselines, ConfigsAreParsedStrictly) {
  auto parse = [](const std::string& text) { return train::parse_baseline_config(text, "test.json"); };
  EXPECT_NO_THROW(parse(R"({"method": "ibvs", "lambda": 0.3})"));
  auto fails_naming = [&](const std::string& text, const std::string& what) {
    try {
      parse(text);
      ADD_FAILURE() << "accepted: " << text;
    } catch (const std::exception& e) {
      EXPECT_NE(std::string(e.what()).find(what), std::string::npos) << e.what();
      EXPECT_NE(std::string(e.what()).find("test.json"), std::string::npos) << e.what();
    }
  };
  fails_naming(R"({"method": "ibvs", "lamda": 0.3})", "lamda");
  fails_naming(R"({"method": "pbvs"})", "method");
  fails_naming(R"({"method": "ibvs", "lambda": -1})", "lambda");
  fails_naming(R"({"method": "ibvs", "vsnet": {"gain": 1}})", "vsnet");
  fails_naming(R"({"method": "vit-vs", "vit_vs": {"min_depth": 2, "max_depth": 1}})", "max_depth");
  fails_naming(R"({"method": "moment-vs", "bounds": {"max_linear_m_s": 0}})", "max_linear_m_s");
  // A vsnet baseline without weights is refused before any trial runs.
  EXPECT_THROW(train::make_baseline_method(parse(R"({"method": "vsnet"})")), std::invalid_argument);
}

TEST(Baselines, TrialsCommandRunsABaselineAndRefusesBadArguments) {
  namespace fs = std::filesystem;
  const fs::path dir = fs::temp_directory_path() / "wmvs_test_baselines";
  fs::remove_all(dir);
  fs::create_directories(dir);
  const std::string log = (dir / "log.txt").string();
  const std::string tiny = source("configs/eval/tiny.json");
  int code = 0;
  std::string out =
      wm::testing::run_cli("trials --config " + tiny + " --baseline " +
                               source("configs/baselines/ibvs.json") + " --out " + (dir / "ibvs").string(),
                           &code, log);
  ASSERT_EQ(code, 0) << out;
  const nlohmann::json report =
      nlohmann::json::parse(wm::testing::read_file((dir / "ibvs/report.json").string()));
  EXPECT_EQ(report.at("method"), "IBVS (4 points)");
  EXPECT_EQ(report.at("method_config").at("method"), "ibvs");
  EXPECT_EQ(report.at("completed"), 2);
  EXPECT_NE(report.at("model_checksum").get<std::string>().find("ibvs config fnv1a64:"), std::string::npos);

  out = wm::testing::run_cli("trials --config " + tiny + " --baseline " +
                                 source("configs/baselines/ibvs.json") + " --model some.wmvs",
                             &code, log);
  EXPECT_NE(code, 0);
  EXPECT_NE(out.find("exactly one of --model and --baseline"), std::string::npos) << out;
  out = wm::testing::run_cli("trials --config " + tiny + " --baseline " +
                                 source("configs/baselines/vsnet_servo.json") + " --weights " +
                                 (dir / "missing.safetensors").string(),
                             &code, log);
  EXPECT_NE(code, 0);
  EXPECT_NE(out.find("missing.safetensors"), std::string::npos) << out;
}
