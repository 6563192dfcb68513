#include "deploy/sim/sim_rig.h"

#include <algorithm>

namespace wm::deploy {

SimRigConfig parse_sim_rig_config(ConfigReader& reader) {
  SimRigConfig c;
  ConfigReader robot = reader.child("robot", true);
  c.robot.tau = robot.number_in("tau", 1e-3, 5.0, c.robot.tau);
  c.robot.latency = robot.number_in("latency", 0.0, 1.0, c.robot.latency);
  c.robot.speed_scale = robot.number_in("speed_scale", 0.01, 1.0, c.robot.speed_scale);
  c.mount_offset = robot.number_in("mount_offset", 0.0, 0.5, c.mount_offset);
  robot.finish();
  ConfigReader scene = reader.child("scene", true);
  c.scene = parse_scene_config(scene);
  scene.finish();
  return c;
}

namespace {
Pose mount_pose(double offset) {
  Pose m = Pose::Identity();
  m.translate(Eigen::Vector3d(0, 0, offset));
  return m;
}
}  // namespace

std::vector<Capsule> arm_capsules(const RM75Kinematics& kin, const JointVector& q) {
  std::array<Pose, 8> f = kin.link_frames(q);
  // Radii taper from the shoulder to the wrist like the RM75's housings.
  const double radius[8] = {0.065, 0.06, 0.055, 0.05, 0.045, 0.042, 0.04, 0.035};
  std::vector<Capsule> caps;
  Eigen::Vector3d prev = f[0].translation();
  for (int i = 1; i < 8; ++i) {
    Eigen::Vector3d p = f[i].translation();
    if ((p - prev).norm() < 1e-6) continue;  // consecutive frames sharing an origin (a = d = 0)
    Capsule c;
    c.a = prev, c.b = p, c.radius = radius[i];
    caps.push_back(c);
    prev = p;
  }
  // The end-effector mount: flange to just behind the board.
  Eigen::Vector3d board = kin.tool(q).translation(), flange = f[7].translation();
  if ((board - flange).norm() > 0.02) {
    Capsule m;
    // Ends (cap included) 10 mm behind the board so it never pokes through the printed face.
    const double radius = 0.02, len = std::max(0.0, (board - flange).norm() - radius - 0.01);
    m.a = flange, m.b = flange + (board - flange).normalized() * len, m.radius = radius;
    m.color = Eigen::Vector3f(0.25f, 0.25f, 0.27f);
    caps.push_back(m);
  }
  return caps;
}

SimRig::SimRig(const SimRigConfig& cfg, const JointVector& q0)
    : cfg_(cfg), robot_(cfg.robot, clock_, q0), kin_(mount_pose(cfg.mount_offset)), renderer_(cfg.scene) {
  camera_.rig = this;
}

SceneState SimRig::scene_at(const JointVector& q, double t) const {
  SceneState s;
  s.links = arm_capsules(kin_, q);
  s.target_pose = kin_.tool(q);
  s.time = t;
  return s;
}

RenderOutput SimRig::render_now(uint64_t frame_seed) {
  RobotState st = robot_.read_state();  // advances the simulated arm to now
  return renderer_.render(scene_at(st.q, clock_.now()), frame_seed);
}

bool SimRig::RigCamera::grab(Frame& out) {
  last = rig->render_now(seed++);
  out.rgb = last.rgb;
  if (depth_sensor)
    out.depth = last.depth;
  else
    out.depth.release();
  out.stamp = rig->clock_.now();
  return true;
}

Intrinsics SimRig::RigCamera::intrinsics() const { return rig->cfg_.scene.intrinsics; }

}  // namespace wm::deploy
