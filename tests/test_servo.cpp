// The runtime's control loop: its policy updates equal the training modules' for a fixed input sequence, each
// safety trigger stops the arm within one control cycle, the steady-state cycle allocates nothing, the
// executable links no training code, and Ctrl-C stops it cleanly.
#include <fcntl.h>
#include <gtest/gtest.h>
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <atomic>
#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <limits>
#include <new>
#include <thread>

#include "cli_util.h"
#include "core/autograd.h"
#include "core/ops/elementwise.h"
#include "core/ops/shape_ops.h"
#include "deploy/runtime/servo_loop.h"
#include "runtime_fixture.h"

// ------------------------------------------------------------------------------------- counting allocator
// The replacement pairs malloc with free; GCC cannot see that pairing across the inlined call sites.
#pragma GCC diagnostic ignored "-Wmismatched-new-delete"
namespace {
std::atomic<bool> g_counting{false};
std::atomic<int64_t> g_allocations{0};
}  // namespace
void* operator new(size_t n) {
  if (g_counting.load(std::memory_order_relaxed)) g_allocations.fetch_add(1, std::memory_order_relaxed);
  if (void* p = std::malloc(n ? n : 1)) return p;
  throw std::bad_alloc();
}
void operator delete(void* p) noexcept { std::free(p); }
void operator delete(void* p, size_t) noexcept { std::free(p); }

namespace fs = std::filesystem;
using namespace wm;
using namespace wm::deploy;

namespace {

constexpr double kInf = std::numeric_limits<double>::infinity();

fs::path dir() {
  static const fs::path d = [] {
    fs::path p = fs::temp_directory_path() / "wmvs_test_servo";
    fs::create_directories(p);
    return p;
  }();
  return d;
}

const wm::testing::RuntimeModelFixture& fixture() {
  static const wm::testing::RuntimeModelFixture f((dir() / "model.wmvs").string());
  return f;
}

struct FakeCamera final : Camera {
  const Clock& clock;
  cv::Mat image = cv::Mat(480, 640, CV_8UC3, cv::Scalar(90, 120, 150));
  double freeze_at = kInf;  // frames stop getting newer from here on
  explicit FakeCamera(const Clock& c) : clock(c) {}
  bool grab(Frame& out) override {
    out.rgb = image;  // shares the buffer: no allocation
    out.stamp = std::min(clock.now(), freeze_at);
    return true;
  }
  Intrinsics intrinsics() const override { return {}; }
};

struct FakeRobot final : Robot {
  const Clock& clock;
  JointVector q{0.1, 0.5, 0.2, 1.0, 0.9, -0.1, 0.5};
  double fault_at = kInf, limit_at = kInf, send_fault_at = kInf;
  int stops = 0;
  double stop_time = -1;
  int64_t sent = 0;
  explicit FakeRobot(const Clock& c) : clock(c) {}
  RobotState read_state() override {
    RobotState s;
    s.stamp = clock.now();
    s.q = q;
    if (clock.now() >= limit_at) s.q[3] = MotionLimits().upper[3] + 0.05;
    if (clock.now() >= fault_at) s.ok = false, s.error = "arm_err 0x1";
    return s;
  }
  void send_joint_targets(const JointVector& target) override {
    if (clock.now() >= send_fault_at) throw std::runtime_error("connection lost");
    q = target;  // an ideal arm
    ++sent;
  }
  void stop() override {
    if (stops++ == 0) stop_time = clock.now();
  }
};

// Fixed adapter inputs, cycled; optionally unreliable or non-finite from a time on.
struct FakePerception final : ServoPerception {
  const Clock& clock;
  std::vector<float> goal;
  std::vector<std::vector<float>> frames;
  size_t next = 0;
  double unreliable_at = kInf, nan_at = kInf;
  double delay_s = 0;  // a slow perception
  FakePerception(const Clock& c, int64_t n, int count) : clock(c), goal(size_t(n)) {
    Rng rng(9);
    for (float& v : goal) v = float(rng.normal());
    for (int k = 0; k < count; ++k) {
      frames.emplace_back(size_t(n));
      for (float& v : frames.back()) v = float(rng.normal());
    }
  }
  const float* goal_input() const override { return goal.data(); }
  bool process(const cv::Mat&, float* input) override {
    if (delay_s > 0) std::this_thread::sleep_for(std::chrono::duration<double>(delay_s));
    const std::vector<float>& f = frames[next++ % frames.size()];
    std::copy(f.begin(), f.end(), input);
    if (clock.now() >= nan_at) input[0] = std::numeric_limits<float>::quiet_NaN();
    return clock.now() < unreliable_at;
  }
};

ServoConfig test_config() {
  ServoConfig c;
  c.control_period_s = 0.2;
  c.max_duration_s = 4.0;
  c.safety.max_frame_age_s = 0.5;
  c.safety.lost_target_s = 0.5;
  return c;
}

struct Rig {
  SimClock clock;
  FakeCamera camera{clock};
  FakeRobot robot{clock};
  FrozenModel model{fixture().path};
  FakePerception perception{clock, model.input_floats(), 5};
};

// Runs the loop; returns the outcome and checks the arm was stopped exactly once, at the end.
ServoOutcome run(Rig& rig, const ServoConfig& cfg = test_config()) {
  ServoLoop loop(cfg, rig.model, rig.perception, rig.camera, rig.robot, rig.clock);
  std::atomic<bool> interrupt{false};
  const ServoOutcome out = loop.run(interrupt);
  EXPECT_EQ(rig.robot.stops, 1);
  EXPECT_DOUBLE_EQ(rig.robot.stop_time, out.t_end);
  return out;
}

}  // namespace

TEST(ServoController, UpdatesEqualTheTrainingModulesOverAFixedSequence) {
  const wm::testing::RuntimeModelFixture& fx = fixture();
  FrozenModel model(fx.path);
  GainConfig gain;
  ServoController controller(model, gain, 0.2);
  const int64_t n = model.input_floats(), L = fx.wm_cfg.tokens(), D = fx.wm_cfg.latent;
  Rng rng(3);
  auto random_input = [&] {
    std::vector<float> x(static_cast<size_t>(n));
    for (float& v : x) v = float(rng.normal());
    return x;
  };
  const std::vector<float> goal = random_input();
  controller.start(goal.data());
  std::vector<std::vector<float>> inputs;
  std::vector<JointVector> qs;
  std::vector<double> ts;
  NoGradGuard ng;
  auto tensor = [](const std::vector<float>& v, const Shape& s) { return Tensor::from_floats(v, s); };
  const Tensor z_g = fx.wm->encoder->encode_goal(fx.wm->adapter->forward(tensor(goal, {1, 33, 32, 32})));
  for (int k = 0; k < 12; ++k) {  // longer than the history: the ring buffer shifts
    inputs.push_back(random_input());
    JointVector q;
    for (int j = 0; j < 7; ++j) q[size_t(j)] = 0.3 * std::sin(0.3 * k + j);
    qs.push_back(q);
    ts.push_back(k == 0 ? 0.0 : ts.back() + 0.2 + 0.01 * (k % 3));  // uneven intervals
    const PolicyUpdate& u = controller.update(inputs.back().data(), q, ts.back());

    // The training windows' view of step k: frames k−h … k, the ones before 0 repeating frame 0 with no
    // previous action and the nominal Δt.
    std::vector<float> v, qv, av, dtv;
    for (int64_t i = 0; i < L; ++i) {
      const int64_t raw = k - (L - 1) + i, j = std::max<int64_t>(raw, 0);
      const Tensor vj = fx.wm->adapter->forward(tensor(inputs[size_t(j)], {1, 33, 32, 32}));
      for (float f : vj.to_floats()) v.push_back(f);
      for (int c = 0; c < 7; ++c) qv.push_back(float(qs[size_t(j)][size_t(c)]));
      for (int c = 0; c < 7; ++c)
        av.push_back(raw > 0 ? float((qs[size_t(j)][size_t(c)] - qs[size_t(j - 1)][size_t(c)]) /
                                     (ts[size_t(j)] - ts[size_t(j - 1)]))
                             : 0.0f);
      dtv.push_back(raw > 0 ? float(ts[size_t(j)] - ts[size_t(j - 1)]) : 0.2f);
    }
    const Tensor q_hist = tensor(qv, {1, L, 7});
    const Tensor z =
        fx.wm->encoder->forward(tensor(v, {1, L, D}), q_hist, tensor(av, {1, L, 7}), tensor(dtv, {1, L, 1}));
    const std::vector<float> e = fx.wm->err->forward(z, z_g).to_floats();
    const std::vector<float> a = fx.policy->forward(z, z_g, q_hist).to_floats();
    double sq = 0;
    for (int c = 0; c < 4; ++c) EXPECT_NEAR(u.e_hat[size_t(c)], e[size_t(c)], 1e-4) << "step " << k;
    for (float x : e) sq += double(x) * x;
    EXPECT_NEAR(u.d_hat, std::sqrt(sq / 4), 1e-4) << "step " << k;
    for (int c = 0; c < 7; ++c)
      EXPECT_NEAR(u.action[size_t(c)], a[size_t(c)], 1e-4 * (1 + std::abs(a[size_t(c)])));
    // The bounded gain: clamp(d / saturation, minimum, 1) on the policy's output.
    const double g = std::clamp(u.d_hat / gain.saturation, gain.minimum, 1.0);
    EXPECT_NEAR(u.gain, g, 1e-12);
    for (int c = 0; c < 7; ++c) EXPECT_NEAR(u.scaled[size_t(c)], g * u.action[size_t(c)], 1e-12);
  }
}

TEST(ServoSafety, EachTriggerStopsTheArmWithinOneControlCycle) {
  const double period = test_config().control_period_s, eps = 1e-9;
  {  // a frame that stops getting newer: stale once older than 0.5 s
    Rig rig;
    rig.camera.freeze_at = 1.0;
    const ServoOutcome out = run(rig);
    EXPECT_EQ(out.cause, StopCause::kStaleFrame) << out.reason;
    EXPECT_GT(out.t_end, 1.5 - eps);
    EXPECT_LE(out.t_end, 1.5 + period + eps);
  }
  {  // the tracker unreliable from t = 1: lost for longer than 0.5 s
    Rig rig;
    rig.perception.unreliable_at = 1.0;
    const ServoOutcome out = run(rig);
    EXPECT_EQ(out.cause, StopCause::kTargetLost) << out.reason;
    EXPECT_GT(out.t_end,
              1.0 + 0.5 - period - eps);  // not before it was lost for the limit (last reliable 0.8)
    EXPECT_LE(out.t_end, 1.0 + 0.5 + period + eps);
  }
  {  // the driver reports a fault
    Rig rig;
    rig.robot.fault_at = 1.0;
    const ServoOutcome out = run(rig);
    EXPECT_EQ(out.cause, StopCause::kDriverFault);
    EXPECT_NE(out.reason.find("arm_err 0x1"), std::string::npos) << out.reason;
    EXPECT_LE(out.t_end, 1.0 + period + eps);
  }
  {  // the driver fails to send a target
    Rig rig;
    rig.robot.send_fault_at = 1.0;
    const ServoOutcome out = run(rig);
    EXPECT_EQ(out.cause, StopCause::kDriverFault);
    EXPECT_NE(out.reason.find("connection lost"), std::string::npos) << out.reason;
    EXPECT_LE(out.t_end, 1.0 + period + eps);
  }
  {  // a non-finite model output (a NaN in the adapter input propagates)
    Rig rig;
    rig.perception.nan_at = 1.0;
    const ServoOutcome out = run(rig);
    EXPECT_EQ(out.cause, StopCause::kNonFinite) << out.reason;
    EXPECT_LE(out.t_end, 1.0 + period + eps);
    EXPECT_GE(out.t_end, 1.0 - eps);
  }
  {  // a measured joint outside the safe range
    Rig rig;
    rig.robot.limit_at = 1.0;
    const ServoOutcome out = run(rig);
    EXPECT_EQ(out.cause, StopCause::kJointLimit);
    EXPECT_NE(out.reason.find("joint 4"), std::string::npos) << out.reason;
    EXPECT_LE(out.t_end, 1.0 + period + eps);
  }
  {  // no trigger: runs to its duration and still stops the arm at the end
    Rig rig;
    const ServoOutcome out = run(rig);
    EXPECT_EQ(out.cause, StopCause::kDuration);
    EXPECT_EQ(out.cycles, 20);
    EXPECT_GT(rig.robot.sent, 100);  // ≈ 30 Hz targets
  }
}

TEST(ServoLoop, SteadyStateCycleAllocatesNothing) {
  Rig rig;
  ServoConfig cfg = test_config();
  cfg.max_duration_s = 10;
  ServoLoop loop(cfg, rig.model, rig.perception, rig.camera, rig.robot, rig.clock);
  std::FILE* log = std::fopen((dir() / "cycles.jsonl").c_str(), "w");
  ASSERT_TRUE(log);
  loop.set_log(log);
  int64_t counted = 0, cycles = 0;
  const ServoLoop::Observer observer = [&](const Frame&, const CycleRecord& r) {
    if (r.cycle == 5) g_allocations = 0, g_counting = true;  // after warm-up (first log line, first cycles)
    if (r.cycle == 45) g_counting = false, counted = g_allocations.load();
    cycles = r.cycle;
    return true;
  };
  std::atomic<bool> interrupt{false};
  loop.run(interrupt, observer);
  g_counting = false;
  std::fclose(log);
  EXPECT_GE(cycles, 45);
  EXPECT_EQ(counted, 0) << "heap allocations in 40 control cycles (and their ≈ 240 interpolator ticks)";
  // The counter works: an allocation in the window is seen.
  g_allocations = 0, g_counting = true;
  auto* p = new std::vector<int>(100);
  g_counting = false;
  delete p;
  EXPECT_GE(g_allocations.load(), 1);
}

// On wall-clock time the interpolator streams from its own thread: a control cycle that spends 150 ms in
// perception does not hold the 30 Hz targets back (on the loop's own thread, ≈ 2 targets would fit in the
// 50 ms left of each 200 ms cycle).
TEST(ServoLoop, InterpolatorThreadKeepsStreamingDuringSlowCycles) {
  WallClock clock;
  FakeCamera camera(clock);
  FakeRobot robot(clock);
  FrozenModel model(fixture().path);
  FakePerception perception(clock, model.input_floats(), 3);
  perception.delay_s = 0.15;
  ServoConfig cfg = test_config();
  cfg.max_duration_s = 1.5;
  cfg.interpolator_thread = true;
  ServoLoop loop(cfg, model, perception, camera, robot, clock);
  std::atomic<bool> interrupt{false};
  const ServoOutcome out = loop.run(interrupt);
  EXPECT_EQ(out.cause, StopCause::kDuration) << out.reason;
  EXPECT_GE(out.targets_sent, 30) << "targets in 1.5 s at up to 30 Hz (≥ 20 Hz even on a busy machine)";
  EXPECT_LE(out.targets_sent, 50);  // never above 30 Hz: the run ends within a control period after 1.5 s
  EXPECT_EQ(robot.stops, 1);
  // A driver failure on the interpolator thread stops the arm within a control cycle.
  FakeRobot failing(clock);
  failing.send_fault_at = clock.now() + 0.5;
  ServoLoop loop2(cfg, model, perception, camera, failing, clock);
  const ServoOutcome out2 = loop2.run(interrupt);
  EXPECT_EQ(out2.cause, StopCause::kDriverFault) << out2.reason;
  EXPECT_LE(out2.t_end, failing.send_fault_at + cfg.control_period_s + 0.1);
  EXPECT_EQ(failing.stops, 1);
}

TEST(ServoExecutable, LinksNoTensorTapeOptimizerTrainingOrHdf5Code) {
  const std::string out = (dir() / "nm.txt").string();
  ASSERT_EQ(std::system(("nm -C " + std::string(WMVS_SERVO) + " > " + out).c_str()), 0);
  const std::string symbols = wm::testing::read_file(out);
  ASSERT_GT(symbols.size(), 10000u);
  EXPECT_NE(symbols.find("wm::deploy::FrozenModel::act"), std::string::npos);
  for (const char* banned : {"wm::Tensor", "wm::Node", "wm::NoGradGuard", "wm::AdamBase", "wm::Optimizer",
                             "wm::nn::Module", "wm::train::", "wm::data::", "H5F", "H5D"})
    EXPECT_EQ(symbols.find(banned), std::string::npos) << banned << " is linked into wmvs-servo";
}

TEST(ServoExecutable, HelpBadInputAndACleanStopOnSigint) {
  int code = 0;
  const std::string cap = (dir() / "servo_out.txt").string();
  auto servo = [&](const std::string& args) {
    const int rc = std::system((std::string(WMVS_SERVO) + " " + args + " > " + cap + " 2>&1").c_str());
    code = WIFEXITED(rc) ? WEXITSTATUS(rc) : -1;
    return wm::testing::read_file(cap);
  };
  EXPECT_NE(servo("--help").find("usage: wmvs-servo"), std::string::npos);
  EXPECT_EQ(code, 0);
  std::string log = servo("--model " + (dir() / "missing.wmvs").string());
  EXPECT_EQ(code, 1);
  EXPECT_NE(log.find("missing.wmvs"), std::string::npos) << log;
  log = servo("--model " + fixture().path + " --bogus 1");
  EXPECT_EQ(code, 1);
  EXPECT_NE(log.find("--bogus"), std::string::npos) << log;

  // The simulated rig with an unbounded run, interrupted by SIGINT: the arm stops, the exit is clean.
  const std::string config = (dir() / "sim.json").string();
  {
    nlohmann::json c = nlohmann::json::parse(
        wm::testing::read_file(std::string(WMVS_SOURCE_DIR) + "/configs/deploy/sim.json"));
    c["servo"]["max_duration_s"] = 0;
    std::ofstream(config) << c.dump();
  }
  const pid_t pid = fork();
  ASSERT_GE(pid, 0);
  if (pid == 0) {
    const int fd = ::open(cap.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
    dup2(fd, 1), dup2(fd, 2);
    execl(WMVS_SERVO, WMVS_SERVO, "--model", fixture().path.c_str(), "--config", config.c_str(), nullptr);
    _exit(127);
  }
  ::sleep(4);
  ::kill(pid, SIGINT);
  int status = 0;
  ASSERT_EQ(waitpid(pid, &status, 0), pid);
  ASSERT_TRUE(WIFEXITED(status)) << wm::testing::read_file(cap);
  EXPECT_EQ(WEXITSTATUS(status), 0) << wm::testing::read_file(cap);
  EXPECT_NE(wm::testing::read_file(cap).find("stopped: interrupted"), std::string::npos)
      << wm::testing::read_file(cap);
}
