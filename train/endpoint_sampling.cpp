#include "train/endpoint_sampling.h"

#include <string>
#include <vector>

namespace wm::train {

using deploy::JointVector;
using deploy::kJoints;

uint64_t mix_seed(uint64_t a, uint64_t b) {
  uint64_t z = a * 0x9e3779b97f4a7c15ULL + b + 0x632be59bd9b4e019ULL;
  z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
  z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
  return z ^ (z >> 31);
}

Workspace parse_workspace(ConfigReader& ws, const Workspace& fallback) {
  auto joints = [&](const std::string& key, const JointVector& def) {
    const std::vector<double> v = ws.numbers(key, kJoints, std::vector<double>(def.begin(), def.end()));
    JointVector q;
    for (int i = 0; i < kJoints; ++i) q[size_t(i)] = v[size_t(i)];
    return q;
  };
  Workspace w;
  w.nominal_q = joints("nominal_q", fallback.nominal_q);
  w.half_range = joints("half_range", fallback.half_range);
  for (int i = 0; i < kJoints; ++i)
    if (w.half_range[size_t(i)] < 0) ws.fail("half_range", "half-widths must be non-negative");
  w.limit_margin = ws.number_in("limit_margin", 0, 1, fallback.limit_margin);
  if (!deploy::within_limits(w.nominal_q, deploy::rm75_limits(), w.limit_margin))
    ws.fail("nominal_q", "lies outside the RM75 joint limits (less the margin)");
  return w;
}

std::pair<JointVector, JointVector> draw_endpoint_pair(Rng& rng, const Workspace& ws) {
  std::pair<JointVector, JointVector> p;
  for (int i = 0; i < kJoints; ++i) {
    const size_t j = size_t(i);
    p.first[j] = ws.nominal_q[j] + rng.uniform(-1, 1) * ws.half_range[j];
    p.second[j] = ws.nominal_q[j] + rng.uniform(-1, 1) * ws.half_range[j];
  }
  return p;
}

bool pair_within_limits(const std::pair<JointVector, JointVector>& pair, const Workspace& ws) {
  const deploy::JointLimits lim = deploy::rm75_limits();
  return deploy::within_limits(pair.first, lim, ws.limit_margin) &&
         deploy::within_limits(pair.second, lim, ws.limit_margin);
}

std::optional<deploy::TagDetection> detect_tag_at(const deploy::SimRig& rig,
                                                  const deploy::TagDetector& detector, const JointVector& q,
                                                  uint64_t frame_seed) {
  return detector.detect(rig.renderer().render(rig.scene_at(q, 0), frame_seed).rgb);
}

}  // namespace wm::train
