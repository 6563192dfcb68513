#pragma once
// The interface every controller runs behind (SPEC §7, §9): the WM-VS policy and the paper's baselines
// alike. The servo loop hands each control cycle's camera frame, the measured joints and the loop time, and
// gets back a joint-velocity command; the motion limits, the interpolator and the safety watchdogs are the
// loop's, shared by all methods. What a controller may read of the frame is its own business and stated by
// each one: WM-VS reads RGB only; the depth image is present only when the camera is an RGB-D camera (the
// ViT-VS-E2H baseline asks for it).
#include <cmath>
#include <limits>

#include "deploy/camera.h"
#include "deploy/types.h"

namespace wm::deploy {

struct PolicyUpdate;  // deploy/runtime/servo_controller.h: WM-VS's details, for the log

struct ControlUpdate {
  JointVector velocity{};  // rad/s, before the loop's gain-free motion limits
  // The controller's own estimate of the target is usable (WM-VS: the tracker; the baselines: their
  // detections or correspondences). The loop stops the arm when it stays false for
  // SafetyConfig.lost_target_s.
  bool reliable = false;
  // The controller's own progress signal, logged beside the evaluator's errors: d(ê) for WM-VS, the feature
  // error ‖s − s*‖ for the image-based laws; NaN when it has none this cycle.
  double progress = std::numeric_limits<double>::quiet_NaN();
  const PolicyUpdate* policy = nullptr;  // WM-VS only
  double perception_ms = 0;              // of the update's time, what went into reading the frame
};

class VisualController {
 public:
  virtual ~VisualController() = default;
  // Names the method in logs and reports.
  virtual const char* name() const = 0;
  // Whether the camera must deliver Frame::depth (an RGB-D camera); false for every RGB-only method.
  virtual bool needs_depth() const { return false; }
  // Called once before the first update of a run (clears histories).
  virtual void start(double t) = 0;
  // One control update. Throws (std::exception with context) when the frame cannot be processed; the loop
  // then stops the arm and says why.
  virtual const ControlUpdate& update(const Frame& frame, const JointVector& q, double t) = 0;
};

}  // namespace wm::deploy
