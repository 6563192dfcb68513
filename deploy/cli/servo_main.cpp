// wmvs-servo: the deployment runtime. Links the inference kernels, the modules' configs and deploy/ only: no
// Tensor, tape, optimizer, training code or HDF5 (tests/test_servo.cpp checks the executable's symbols).
#include <csignal>
#include <cstdio>
#include <cstring>
#include <map>
#include <memory>
#include <string>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "core/config.h"
#include "deploy/cameras/image_folder_camera.h"
#include "deploy/cameras/video_camera.h"
#include "deploy/drivers/realman_driver.h"
#include "deploy/runtime/servo_loop.h"
#include "deploy/runtime/sim_goal.h"
#include "deploy/sim/sim_rig.h"

namespace {

using namespace wm::deploy;

std::atomic<bool> g_interrupt{false};
void on_signal(int) { g_interrupt.store(true); }

const char* kUsage =
    "usage: wmvs-servo --model model.wmvs [--config configs/deploy/sim.json]\n"
    "                  [--camera sim|device:N|video:PATH|folder:DIR] [--robot sim|realman]\n"
    "                  [--goal-image goal.png --goal-roi x,y,w,h] [--log cycles.jsonl] [--max-cycles N]\n"
    "\n"
    "Drives the arm with an exported WM-VS model (wmvs export): each control cycle (≈ 5 Hz) takes the\n"
    "latest frame, tracks the target against the goal image, runs the adapter, the temporal encoder over\n"
    "the last h+1 keyframes and the policy, attenuates the command by a bounded gain from the predicted\n"
    "error d(ê), enforces joint position, speed and acceleration limits, and an interpolator streams joint\n"
    "targets at up to 30 Hz (never more than 10° apart). It stops the arm and says why on a stale frame,\n"
    "a target lost for too long, a driver fault, a non-finite output or a joint-limit violation, and on\n"
    "Ctrl-C. No depth, tag or ground truth is used.\n"
    "\n"
    "  --model F        the exported model file\n"
    "  --config F       {\"servo\": {...}, \"sim\": {...}, \"realman\": {...}} (configs/deploy/*.json)\n"
    "  --camera C       sim (default with --robot sim), device:N (OpenCV VideoCapture), video:PATH,\n"
    "                   folder:DIR (images replayed in name order, stamped when read)\n"
    "  --robot R        sim (the simulated RM75; default) or realman (JSON/TCP, SPEC §3)\n"
    "  --goal-image F   the goal image (RGB file) and --goal-roi its target's box in px; with the\n"
    "                   simulator the goal comes from the config's sim.goal_q instead\n"
    "  --log F          one JSON line per control cycle: times, latency per stage, joints, d(ê)\n"
    "  --max-cycles N   stop after N control cycles\n"
    "\n"
    "Exit status: 0 after a requested stop (duration, cycles, Ctrl-C), 3 after a safety stop, 1 on an\n"
    "error (bad arguments, an unreadable or mismatched model file, a driver that cannot connect).\n";

struct Args {
  std::map<std::string, std::string> opts;
  bool help = false;
};

Args parse(int argc, char** argv) {
  static const char* kKeys[] = {"model",      "config",   "camera", "robot",
                                "goal-image", "goal-roi", "log",    "max-cycles"};
  Args a;
  for (int i = 1; i < argc; ++i) {
    std::string s = argv[i];
    if (s == "--help" || s == "-h") {
      a.help = true;
      continue;
    }
    bool known = false;
    for (const char* k : kKeys) known |= s == std::string("--") + k;
    if (!known) throw std::invalid_argument("unknown option '" + s + "' (see --help)");
    if (i + 1 >= argc) throw std::invalid_argument(s + " needs a value");
    a.opts[s.substr(2)] = argv[++i];
  }
  return a;
}

// A replayed source stamped when read, on the runtime's clock: the replay is the runtime's live camera.
class RestampedCamera final : public Camera {
 public:
  RestampedCamera(std::unique_ptr<Camera> inner, const Clock& clock)
      : inner_(std::move(inner)), clock_(clock) {}
  bool grab(Frame& out) override {
    if (!inner_->grab(out)) return false;
    out.stamp = clock_.now();
    return true;
  }
  Intrinsics intrinsics() const override { return inner_->intrinsics(); }

 private:
  std::unique_ptr<Camera> inner_;
  const Clock& clock_;
};

JointVector joints(wm::ConfigReader& r, const std::string& key) {
  const std::vector<double> v = r.numbers(key, kJoints);
  JointVector q;
  for (int j = 0; j < kJoints; ++j) q[size_t(j)] = v[size_t(j)];
  return q;
}

cv::Rect parse_roi(const std::string& s) {
  int x, y, w, h;
  char tail;
  if (std::sscanf(s.c_str(), "%d,%d,%d,%d%c", &x, &y, &w, &h, &tail) != 4)
    throw std::invalid_argument("--goal-roi '" + s + "': expected x,y,w,h in px");
  return {x, y, w, h};
}

int run(const Args& a) {
  // From the start: a Ctrl-C during set-up (loading, goal association) ends the run before the arm moves.
  std::signal(SIGINT, on_signal);
  auto opt = [&](const std::string& k, const std::string& fallback = "") {
    auto it = a.opts.find(k);
    return it == a.opts.end() ? fallback : it->second;
  };
  if (opt("model").empty()) throw std::invalid_argument("--model is required (see --help)");
  const FrozenModel model(opt("model"));
  const ModelInfo& info = model.info();

  nlohmann::json raw = nlohmann::json::object();
  const std::string config_path = opt("config");
  wm::ConfigReader root =
      config_path.empty() ? wm::ConfigReader(raw, "(defaults)") : wm::ConfigReader::from_file(config_path);
  wm::ConfigReader servo_reader = root.child("servo", true);
  ServoConfig cfg = parse_servo_config(servo_reader);
  if (!opt("max-cycles").empty()) cfg.max_cycles = std::stoll(opt("max-cycles"));
  // On wall-clock time targets stream from their own thread; the simulator's clock is the loop's to advance.
  if (opt("robot", "sim") == "sim" && cfg.interpolator_thread)
    throw std::invalid_argument("servo.interpolator_thread needs wall-clock time: not with --robot sim");
  if (opt("robot", "sim") != "sim") cfg.interpolator_thread = true;
  const std::string robot_kind = opt("robot", "sim");
  if (robot_kind != "sim" && robot_kind != "realman") throw std::invalid_argument("--robot: sim or realman");
  const std::string camera_kind = opt("camera", robot_kind == "sim" ? "sim" : "");
  if (camera_kind.empty()) throw std::invalid_argument("--camera is required with --robot realman");
  if ((camera_kind == "sim") != (robot_kind == "sim"))
    throw std::invalid_argument(
        "the simulated camera watches the simulated arm only: use --camera sim with --robot sim");

  wm::ConfigReader sim_reader = root.child("sim", true);
  wm::ConfigReader realman_reader = root.child("realman", true);
  std::unique_ptr<SimRig> rig;
  std::unique_ptr<Robot> real_robot;
  std::unique_ptr<Camera> camera;
  WallClock wall;
  GoalImage goal;
  if (robot_kind == "sim") {
    wm::ConfigReader rig_reader = sim_reader.child("rig", true);
    const SimRigConfig rig_cfg = parse_sim_rig_config(rig_reader);
    const JointVector start = joints(sim_reader, "start_q"), goal_q = joints(sim_reader, "goal_q");
    const uint64_t seed = uint64_t(sim_reader.integer_in("seed", 0, int64_t(1) << 40, 1));
    sim_reader.finish();
    rig = std::make_unique<SimRig>(rig_cfg, goal_q);
    goal = render_sim_goal(*rig, goal_q, info, seed);
    rig->sim_robot().reset(start);
    rig->set_noise_seed(seed + 1);
  } else {
    sim_reader.finish();
    real_robot = std::make_unique<RealManRobot>(parse_realman_config(realman_reader));
  }
  if (robot_kind == "sim") realman_reader.finish();
  root.finish();
  Clock& clock = rig ? static_cast<Clock&>(rig->clock()) : static_cast<Clock&>(wall);
  if (camera_kind == "sim") {
    // the rig's own camera
  } else if (camera_kind.rfind("device:", 0) == 0) {
    camera = std::make_unique<VideoCaptureCamera>(std::stoi(camera_kind.substr(7)), info.camera, &clock);
  } else if (camera_kind.rfind("video:", 0) == 0) {
    camera = std::make_unique<RestampedCamera>(
        std::make_unique<VideoCaptureCamera>(camera_kind.substr(6), info.camera), clock);
  } else if (camera_kind.rfind("folder:", 0) == 0) {
    camera = std::make_unique<RestampedCamera>(
        std::make_unique<ImageFolderCamera>(camera_kind.substr(7), info.camera), clock);
  } else {
    throw std::invalid_argument("--camera '" + camera_kind + "': sim, device:N, video:PATH or folder:DIR");
  }
  if (!rig) {
    if (opt("goal-image").empty() || opt("goal-roi").empty())
      throw std::invalid_argument("--goal-image and --goal-roi are required with a real camera");
    cv::Mat bgr = cv::imread(opt("goal-image"), cv::IMREAD_COLOR);
    if (bgr.empty()) throw std::runtime_error(opt("goal-image") + ": cannot read the goal image");
    cv::cvtColor(bgr, goal.rgb, cv::COLOR_BGR2RGB);
    goal.mask = goal_mask_from_roi(goal.rgb, parse_roi(opt("goal-roi")));
  }

  TrackerPerception perception(model, goal.rgb, goal.mask);
  Camera& cam = rig && camera_kind == "sim" ? rig->camera() : *camera;
  Robot& robot = rig ? rig->robot() : *real_robot;
  ServoLoop loop(cfg, model, perception, cam, robot, clock);
  std::FILE* log = nullptr;
  if (!opt("log").empty()) {
    log = std::fopen(opt("log").c_str(), "w");
    if (!log) throw std::runtime_error(opt("log") + ": cannot open for writing");
    loop.set_log(log);
  }
  std::fprintf(stderr, "wmvs-servo: %s (%s), camera %s, robot %s\n", opt("model").c_str(),
               model.checksum().c_str(), camera_kind.c_str(), robot_kind.c_str());
  const ServoOutcome out = loop.run(g_interrupt);
  if (log) std::fclose(log);
  std::printf("stopped: %s — %s after %lld control cycles, %lld joint targets, %.2f s\n",
              stop_cause_name(out.cause), out.reason.c_str(), (long long)out.cycles,
              (long long)out.targets_sent, out.t_end);
  return is_safety_stop(out.cause) ? 3 : 0;
}

}  // namespace

int main(int argc, char** argv) {
  try {
    const Args a = parse(argc, argv);
    if (a.help || argc < 2) {
      std::printf("%s", kUsage);
      return a.help ? 0 : 2;
    }
    return run(a);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "wmvs-servo: error: %s\n", e.what());
    return 1;
  }
}
