#pragma once
// Types shared by the robot and camera interfaces, the simulator, the data collector and the runtime.
#include <array>
#include <string>

#include <Eigen/Geometry>

namespace wm::deploy {

constexpr int kJoints = 7;
using JointVector = std::array<double, kJoints>;  // joint positions in rad, velocities in rad/s

// Pinhole intrinsics of a 640×480 camera by default (SPEC §3: HFOV 63.55°, VFOV 49.82°).
struct Intrinsics {
  int width = 640, height = 480;
  double fx = 516.6, fy = 516.8, cx = 320.0, cy = 240.0;
};

// Rigid transform: p_parent = R · p_child + t.
using Pose = Eigen::Isometry3d;

}  // namespace wm::deploy
