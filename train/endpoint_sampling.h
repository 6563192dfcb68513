#pragma once
// Endpoint sampling in the rig's safe joint region, shared by data collection (SPEC §4) and the closed-loop
// trials (SPEC §8): both draw joint configurations uniformly in nominal_q ± half_range, keep them clear of
// the joint limits, and screen them by whether the AprilTag is detected in a rendered frame. The tag is the
// evaluator's measuring tool, used here only to choose endpoints: it never reaches a model or controller.
#include <optional>
#include <utility>

#include "core/config.h"
#include "core/rng.h"
#include "deploy/sim/sim_rig.h"
#include "deploy/tag_detector.h"

namespace wm::train {

struct Workspace {
  deploy::JointVector nominal_q{};   // centre of the safe sampling region (rad)
  deploy::JointVector half_range{};  // half-widths of the region (rad)
  double limit_margin = 0.1;         // rad kept clear of every joint limit
};

// A seed per (run seed, item index), so each trajectory or trial is a pure function of both.
uint64_t mix_seed(uint64_t a, uint64_t b);

// Reads "nominal_q", "half_range" and "limit_margin" of a workspace object (defaults: `fallback`). The
// caller reads its own keys of the same object and calls finish().
Workspace parse_workspace(ConfigReader& ws, const Workspace& fallback = {});

// Two configurations drawn uniformly in the region, joint by joint alternating between them (the order
// collected datasets were drawn in: changing it would change every dataset made from a seed).
std::pair<deploy::JointVector, deploy::JointVector> draw_endpoint_pair(Rng& rng, const Workspace& ws);

// Whether both lie inside the RM75 limits less the margin.
bool pair_within_limits(const std::pair<deploy::JointVector, deploy::JointVector>& pair, const Workspace& ws);

// The tag detected in the frame the rig's camera renders with the arm at rest at q (scene time 0).
std::optional<deploy::TagDetection> detect_tag_at(const deploy::SimRig& rig,
                                                  const deploy::TagDetector& detector,
                                                  const deploy::JointVector& q, uint64_t frame_seed);

}  // namespace wm::train
