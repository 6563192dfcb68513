#include "train/collect.h"

#include <cmath>
#include <fstream>
#include <iterator>
#include <limits>
#include <stdexcept>

#include "core/config.h"
#include "core/rng.h"
#include "deploy/tag_detector.h"
#include "train/endpoint_sampling.h"

namespace wm::train {

using deploy::JointVector;
using deploy::kJoints;

namespace {

double min_jerk(double x) {
  x = std::clamp(x, 0.0, 1.0);
  return x * x * x * (10 - 15 * x + 6 * x * x);
}

// The demonstrator's reference q_ref(t): goal-directed, with a speed profile, an optional pause, a
// mid-course detour, an optional overshoot corrected during the hold, and smooth tracking noise. All
// perturbations vanish at the goal, so each demonstration ends there.
class Reference {
 public:
  Reference(const JointVector& q0, const JointVector& qg, const CollectConfig& cfg, Rng& rng)
      : q0_(q0), qg_(qg), demo_(cfg.demo) {
    duration_ = rng.uniform(demo_.min_duration, demo_.max_duration);
    warp_ = rng.uniform(0.7, 1.4);
    if (rng.uniform() < demo_.pause_probability) {
      pause_at_ = rng.uniform(0.3, 0.7);
      pause_len_ = rng.uniform(0.5, 1.5);
    }
    double norm = 0;
    for (int i = 0; i < kJoints; ++i) {
      detour_dir_[i] = rng.normal() * std::max(cfg.half_range[i], 1e-3);
      norm += detour_dir_[i] * detour_dir_[i];
    }
    double amp = rng.uniform(0.0, demo_.detour) / std::max(std::sqrt(norm), 1e-9);
    for (double& d : detour_dir_) d *= amp;
    if (rng.uniform() < demo_.overshoot_probability) {
      double dist = 0;
      for (int i = 0; i < kJoints; ++i) dist += (qg[i] - q0[i]) * (qg[i] - q0[i]);
      dist = std::sqrt(dist);
      for (int i = 0; i < kJoints; ++i)
        overshoot_[i] = dist > 1e-9 ? demo_.overshoot * (qg[i] - q0[i]) / dist : 0;
    }
    for (int i = 0; i < kJoints; ++i)
      for (int k = 0; k < 3; ++k) {
        noise_amp_[i][k] = demo_.noise * rng.uniform(0.3, 1.0) / 3.0;
        noise_freq_[i][k] = rng.uniform(0.2, 1.0);
        noise_phase_[i][k] = rng.uniform(0.0, 6.283185307179586);
      }
  }

  double total() const { return duration_ + pause_len_ + demo_.hold; }

  JointVector at(double t) const {
    // Motion time with the pause cut out, then the warped minimum-jerk progress s in [0, 1].
    double pause_start = pause_at_ * duration_;
    double tm = t < pause_start ? t : (t < pause_start + pause_len_ ? pause_start : t - pause_len_);
    double s = min_jerk(std::pow(std::clamp(tm / duration_, 0.0, 1.0), warp_));
    double bump = std::sin(M_PI * s);
    // After the motion, an overshoot is taken back over the first second of the hold.
    double after = t - duration_ - pause_len_;
    double over = after <= 0 ? s : 1.0 - min_jerk(after / 1.0);
    JointVector q;
    for (int i = 0; i < kJoints; ++i) {
      double noise = 0;
      for (int k = 0; k < 3; ++k)
        noise += noise_amp_[i][k] * std::sin(6.283185307179586 * noise_freq_[i][k] * t + noise_phase_[i][k]);
      q[i] = q0_[i] + s * (qg_[i] - q0_[i]) + bump * (detour_dir_[i] + noise) + over * overshoot_[i];
    }
    return q;
  }

 private:
  JointVector q0_, qg_, detour_dir_{}, overshoot_{};
  DemonstratorConfig demo_;
  double duration_ = 0, warp_ = 1, pause_at_ = 0.5, pause_len_ = 0;
  double noise_amp_[kJoints][3], noise_freq_[kJoints][3], noise_phase_[kJoints][3];
};

std::array<double, 8> corners_or_nan(const deploy::RenderOutput& r) {
  std::array<double, 8> c;
  for (int i = 0; i < 4; ++i) {
    c[2 * i] = r.tag_in_view ? r.tag_corners[i].x : std::numeric_limits<double>::quiet_NaN();
    c[2 * i + 1] = r.tag_in_view ? r.tag_corners[i].y : std::numeric_limits<double>::quiet_NaN();
  }
  return c;
}

std::array<double, 7> pose7(const deploy::Pose& p) {
  Eigen::Quaterniond qt(p.linear());
  return {p.translation().x(), p.translation().y(), p.translation().z(), qt.w(), qt.x(), qt.y(), qt.z()};
}

double corner_rmse(const deploy::TagDetection& a, const deploy::TagDetection& b) {
  double s = 0;
  for (int i = 0; i < 4; ++i) {
    cv::Point2d d = a.corners[i] - b.corners[i];
    s += d.dot(d);
  }
  return std::sqrt(s / 4);
}

}  // namespace

CollectConfig load_collect_config(const std::string& path) {
  ConfigReader r = ConfigReader::from_file(path);
  CollectConfig c;
  c.seed = uint64_t(r.integer_in("seed", 0, std::numeric_limits<int64_t>::max(), 1));
  c.trajectories = r.integer_in("trajectories", 1, 1000000, c.trajectories);
  c.split_seed = uint64_t(r.integer_in("split_seed", 0, std::numeric_limits<int64_t>::max(), 7));
  c.frame_rate = r.number_in("frame_rate", 0.5, 60, c.frame_rate);
  c.command_rate = r.number_in("command_rate", 1, 200, c.command_rate);
  double ratio = c.command_rate / c.frame_rate;
  if (std::abs(ratio - std::round(ratio)) > 1e-9)
    r.fail("command_rate",
           "must be a whole multiple of frame_rate (" + std::to_string(c.frame_rate) + " Hz)");
  c.settle = r.number_in("settle", 0, 60, c.settle);
  c.jpeg_quality = int(r.integer_in("jpeg_quality", 10, 100, c.jpeg_quality));
  ConfigReader ws = r.child("workspace");
  const Workspace w = parse_workspace(ws, Workspace{c.nominal_q, c.half_range, c.limit_margin});
  c.nominal_q = w.nominal_q, c.half_range = w.half_range, c.limit_margin = w.limit_margin;
  c.min_corner_rmse = ws.number_in("min_corner_rmse", 0, 1000, c.min_corner_rmse);
  c.max_attempts = int(ws.integer_in("max_attempts", 1, 100000, c.max_attempts));
  ws.finish();
  ConfigReader d = r.child("demonstrator", true);
  DemonstratorConfig& m = c.demo;
  m.min_duration = d.number_in("min_duration", 0.2, 120, m.min_duration);
  m.max_duration = d.number_in("max_duration", m.min_duration, 120, std::max(m.max_duration, m.min_duration));
  m.detour = d.number_in("detour", 0, 1.5, m.detour);
  m.noise = d.number_in("noise", 0, 0.5, m.noise);
  m.pause_probability = d.number_in("pause_probability", 0, 1, m.pause_probability);
  m.overshoot_probability = d.number_in("overshoot_probability", 0, 1, m.overshoot_probability);
  m.overshoot = d.number_in("overshoot", 0, 0.5, m.overshoot);
  m.hold = d.number_in("hold", 1.0, 60, m.hold);
  d.finish();
  ConfigReader rig = r.child("rig", true);
  c.rig = deploy::parse_sim_rig_config(rig);
  rig.finish();
  r.finish();
  std::ifstream in(path);
  c.json.assign(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
  return c;
}

data::TrajectoryRecord collect_trajectory(const CollectConfig& cfg, deploy::SimRig& rig, int64_t index) {
  Rng rng(mix_seed(cfg.seed, uint64_t(index)));
  const deploy::JointLimits lim = deploy::rm75_limits();
  const deploy::Intrinsics K = cfg.rig.scene.intrinsics;
  deploy::TagDetector detector(K, cfg.rig.scene.tag_size);  // screening only: never a model input

  // 1. Endpoints inside the safe region with the whole tag detected at both, far enough apart.
  const Workspace ws{cfg.nominal_q, cfg.half_range, cfg.limit_margin};
  JointVector qa{}, qb{};
  bool found = false;
  for (int attempt = 0; attempt < cfg.max_attempts && !found; ++attempt) {
    const auto pair = draw_endpoint_pair(rng, ws);
    qa = pair.first, qb = pair.second;
    if (!pair_within_limits(pair, ws)) continue;
    uint64_t sa = rng.next_u64(), sb = rng.next_u64();
    auto da = detect_tag_at(rig, detector, qa, sa);
    if (!da) continue;
    auto db = detect_tag_at(rig, detector, qb, sb);
    if (!db) continue;
    found = corner_rmse(*da, *db) >= cfg.min_corner_rmse;
  }
  if (!found)
    throw std::runtime_error("collect: no endpoint pair with the tag detectable at both ends after " +
                             std::to_string(cfg.max_attempts) + " attempts (trajectory " +
                             std::to_string(index) +
                             "); widen workspace.half_range or lower workspace.min_corner_rmse");
  const bool a_is_goal = rng.uniform() < 0.5;
  const JointVector qg = a_is_goal ? qa : qb, q0 = a_is_goal ? qb : qa;

  data::TrajectoryRecord rec;
  data::GroundTruth gt;  // evaluation only: kept in its own group, never a model input
  gt.goal_q = qg, gt.initial_q = q0;
  deploy::SimRobot& robot = rig.sim_robot();
  deploy::SimClock& clock = rig.clock();
  clock.reset(0);

  // 2. Goal: settle, capture I_g. 3. Initial endpoint: settle, capture I_0.
  auto capture_endpoint = [&](const JointVector& q, cv::Mat& rgb, std::array<double, 8>& corners,
                              std::array<double, 7>& tcp, cv::Mat& mask, cv::Mat& depth) {
    robot.reset(q);
    clock.sleep_until(clock.now() + cfg.settle);
    deploy::RenderOutput r = rig.render_now(rng.next_u64());
    rgb = r.rgb, corners = corners_or_nan(r), mask = r.target_mask, depth = r.depth;
    tcp = pose7(rig.kinematics().tool(robot.read_state().q));
  };
  capture_endpoint(qg, rec.goal_rgb, gt.goal_tag_corners, gt.goal_tcp_pose, gt.goal_mask, gt.goal_depth);
  capture_endpoint(q0, rec.initial_rgb, gt.initial_tag_corners, gt.initial_tcp_pose, gt.initial_mask,
                   gt.initial_depth);

  // 4. Demonstration back toward the goal: targets streamed at command_rate, logged at frame_rate.
  Reference ref(q0, qg, cfg, rng);
  const int ticks_per_frame = int(std::lround(cfg.command_rate / cfg.frame_rate));
  const double tick = 1.0 / cfg.command_rate;
  const double t_start = clock.now();
  const int64_t ticks = int64_t(std::ceil(ref.total() / tick));
  for (int64_t k = 0; k <= ticks; ++k) {
    double t = k * tick;
    clock.sleep_until(t_start + t);
    if (k % ticks_per_frame == 0) {
      // What a real rig logs comes through the Robot and Camera interfaces; the ground truth of the
      // same frame comes from the simulator's evaluation-only accessor into its own group.
      deploy::RobotState st = rig.robot().read_state();
      rig.set_noise_seed(rng.next_u64());
      deploy::Frame frame;
      rig.camera().grab(frame);
      const deploy::RenderOutput& r = rig.last_ground_truth();
      rec.frames.push_back(frame.rgb);
      rec.t.push_back(t);
      rec.dt.push_back(rec.t.size() == 1 ? 1.0 / cfg.frame_rate : t - rec.t[rec.t.size() - 2]);
      rec.q.push_back(st.q);
      rec.dq.push_back(st.dq);
      gt.tag_corners.push_back(corners_or_nan(r));
      gt.tcp_pose.push_back(pose7(rig.kinematics().tool(st.q)));
      gt.masks.push_back(r.target_mask);
    }
    JointVector target = ref.at(t + tick);
    for (int i = 0; i < kJoints; ++i) target[i] = std::clamp(target[i], lim.lower[i], lim.upper[i]);
    rig.robot().send_joint_targets(target);
  }
  rec.ground_truth = std::move(gt);
  return rec;
}

void collect(const CollectConfig& cfg, data::RawDatasetWriter& out, const std::atomic<bool>& stop,
             const std::function<void(int64_t, int64_t)>& progress) {
  deploy::SimRig rig(cfg.rig, cfg.nominal_q);
  for (int64_t i = out.completed(); i < cfg.trajectories && !stop.load(); ++i) {
    out.append(collect_trajectory(cfg, rig, i));
    if (progress) progress(i + 1, cfg.trajectories);
  }
}

}  // namespace wm::train
