#pragma once
// RealMan RM75-B kinematics: modified (Craig) Denavit-Hartenberg, SPEC §3.
//   T(i-1 -> i) = RotX(alpha[i-1]) · TransX(a[i-1]) · RotZ(q[i]) · TransZ(d[i]),  a = 0 for every joint,
//   alpha = 0, -90, 90, -90, 90, -90, 90 (deg), d = 240.5, 0, 256, 0, 210, 0, 144 (mm).
// Frame 7 is the flange; the tool frame (end-effector mount + board) is a fixed offset from it.
#include <array>
#include <optional>
#include <vector>

#include "deploy/types.h"

namespace wm::deploy {

struct JointLimits {
  JointVector lower, upper;  // rad
  JointVector max_speed;     // rad/s
};

// The RM75-B's joint position and speed limits (SPEC §3).
JointLimits rm75_limits();

class RM75Kinematics {
 public:
  // flange_T_tool: the rigid mount from the flange to the tool frame (the board centre).
  explicit RM75Kinematics(const Pose& flange_T_tool = Pose::Identity());

  // base_T_frame[i] for i = 0 (base) .. 7 (flange).
  std::array<Pose, 8> link_frames(const JointVector& q) const;
  Pose flange(const JointVector& q) const;
  Pose tool(const JointVector& q) const;
  // Geometric Jacobian (6×7, linear velocity rows first, then angular) of the tool-frame origin, both in
  // the base frame: [v; ω] = J · q̇.
  Eigen::Matrix<double, 6, kJoints> jacobian(const JointVector& q) const;
  const Pose& flange_T_tool() const { return flange_T_tool_; }
  // Damped least-squares inverse kinematics of the tool frame from `seed`, kept inside `limits`. Returns
  // nullopt when it does not reach 0.1 mm / 0.01° within `iterations`.
  std::optional<JointVector> inverse(const Pose& base_T_tool, const JointVector& seed,
                                     const JointLimits& limits, int iterations = 200) const;

 private:
  Pose flange_T_tool_;
};

// Whether q lies inside the limits shrunk by `margin` rad on each side.
bool within_limits(const JointVector& q, const JointLimits& limits, double margin = 0);

}  // namespace wm::deploy
