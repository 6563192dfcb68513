#include "train/trial_sampler.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <limits>
#include <stdexcept>

#include "deploy/tag_detector.h"
#include "train/tag_errors.h"

namespace wm::train {

using deploy::JointVector;

double Range::violation(double v) const {
  const double w = std::max(hi - lo, 1e-9);
  return v < lo ? (lo - v) / w : v > hi ? (v - hi) / w : 0.0;
}

namespace {

Range parse_range(ConfigReader& r, const std::string& key, const Range& fallback, double max) {
  const std::vector<double> v = r.numbers(key, 2, std::vector<double>{fallback.lo, fallback.hi});
  if (!(v[0] >= 0 && v[1] >= v[0] && v[1] <= max))
    r.fail(key, "expected [lo, hi] with 0 <= lo <= hi <= " + std::to_string(max));
  return {v[0], v[1]};
}

std::string range_text(const Range& r, const char* unit) {
  char buf[96];
  std::snprintf(buf, sizeof buf, "[%g, %g] %s", r.lo, r.hi, unit);
  return buf;
}

// The tag's corners as the renderer projects them (its ground truth, deploy/sim/renderer.cpp), or false
// when the printed face looks away or a corner leaves the image. A pre-screen only: the detected corners
// decide.
bool projected_corners(const deploy::SimRig& rig, const JointVector& q, TagCorners& out) {
  const deploy::SceneConfig& sc = rig.renderer().config();
  const deploy::Intrinsics& in = sc.intrinsics;
  const deploy::Pose cam_T_target = rig.renderer().camera_pose().inverse() * rig.kinematics().tool(q);
  if (cam_T_target.linear().col(2).dot(cam_T_target.translation()) >= 0) return false;
  const double s = sc.tag_size / 2;
  const Eigen::Vector3d obj[4] = {{-s, s, 0}, {s, s, 0}, {s, -s, 0}, {-s, -s, 0}};
  for (int i = 0; i < 4; ++i) {
    const Eigen::Vector3d p = cam_T_target * obj[i];
    if (p.z() <= 1e-6) return false;
    const double u = in.fx * p.x() / p.z() + in.cx, v = in.fy * p.y() / p.z() + in.cy;
    if (u < 0 || u > in.width - 1 || v < 0 || v > in.height - 1) return false;
    out[size_t(i)] = {u, v};
  }
  return true;
}

}  // namespace

TrialSamplerConfig parse_trial_sampler_config(ConfigReader& r) {
  TrialSamplerConfig c;
  c.seed = uint64_t(r.integer_in("seed", 0, std::numeric_limits<int64_t>::max(), int64_t(c.seed)));
  ConfigReader ws = r.child("workspace");
  c.workspace = parse_workspace(ws, c.workspace);
  ws.finish();
  c.corner_rmse_px = parse_range(r, "corner_rmse_px", c.corner_rmse_px, 1000);
  c.translation_mm = parse_range(r, "translation_mm", c.translation_mm, 3000);
  c.rotation_deg = parse_range(r, "rotation_deg", c.rotation_deg, 180);
  c.max_attempts = r.integer_in("max_attempts", 1, int64_t(1) << 32, c.max_attempts);
  c.prescreen_margin_px = r.number_in("prescreen_margin_px", 0, 1000, c.prescreen_margin_px);
  return c;
}

deploy::SimRigConfig sampling_rig_config(const deploy::SimRigConfig& trial_rig) {
  deploy::SimRigConfig c = trial_rig;
  c.scene.target = "board";
  c.scene.background = "textured";
  c.scene.distractor_enabled = false;
  return c;
}

TcpError tcp_error(const deploy::RM75Kinematics& kin, const JointVector& q, const JointVector& q_goal) {
  const PoseError e = pose_error(kin.tool(q), kin.tool(q_goal));
  return {e.translation_mm, e.rotation_deg};
}

TrialPair sample_trial_pair(const TrialSamplerConfig& cfg, const deploy::SimRig& rig, int64_t index) {
  Rng rng(mix_seed(cfg.seed, uint64_t(index)));
  const deploy::SceneConfig& sc = rig.renderer().config();
  const deploy::TagDetector detector(sc.intrinsics, sc.tag_size);  // screening only
  const Range& cr = cfg.corner_rmse_px;
  const Range pre{std::max(0.0, cr.lo - cfg.prescreen_margin_px), cr.hi + cfg.prescreen_margin_px};
  // For the failure message: the closest pair by the summed range violations, and how far the corner RMSE
  // got at all.
  double best_violation = std::numeric_limits<double>::infinity();
  double closest[3] = {0, 0, 0}, max_rmse_in_view = 0, max_rmse_tcp_ok = 0;
  int64_t rendered = 0;
  for (int64_t attempt = 1; attempt <= cfg.max_attempts; ++attempt) {
    const auto pair = draw_endpoint_pair(rng, cfg.workspace);
    if (!pair_within_limits(pair, cfg.workspace)) continue;
    const TcpError tcp = tcp_error(rig.kinematics(), pair.first, pair.second);
    TagCorners ca, cb;
    if (!projected_corners(rig, pair.first, ca) || !projected_corners(rig, pair.second, cb)) continue;
    const double projected = corner_rmse_px(ca, cb);
    const bool tcp_ok =
        cfg.translation_mm.contains(tcp.translation_mm) && cfg.rotation_deg.contains(tcp.rotation_deg);
    max_rmse_in_view = std::max(max_rmse_in_view, projected);
    if (tcp_ok) max_rmse_tcp_ok = std::max(max_rmse_tcp_ok, projected);
    const double violation = cr.violation(projected) + cfg.translation_mm.violation(tcp.translation_mm) +
                             cfg.rotation_deg.violation(tcp.rotation_deg);
    if (violation < best_violation)
      best_violation = violation, closest[0] = projected, closest[1] = tcp.translation_mm,
      closest[2] = tcp.rotation_deg;
    if (!tcp_ok || !pre.contains(projected)) continue;
    // Seeds drawn only here, so the cheap rejections above do not depend on rendering.
    const uint64_t sa = rng.next_u64(), sb = rng.next_u64();
    const bool a_is_goal = rng.uniform() < 0.5;
    ++rendered;
    const auto da = detect_tag_at(rig, detector, pair.first, sa);
    if (!da) continue;
    const auto db = detect_tag_at(rig, detector, pair.second, sb);
    if (!db) continue;
    const double detected = corner_rmse_px(da->corners, db->corners);
    if (!cr.contains(detected)) continue;
    TrialPair p;
    p.index = index;
    p.goal = a_is_goal ? pair.first : pair.second;
    p.start = a_is_goal ? pair.second : pair.first;
    p.goal_seed = a_is_goal ? sa : sb;
    p.start_seed = a_is_goal ? sb : sa;
    p.corner_rmse_px = detected;
    p.translation_mm = tcp.translation_mm;
    p.rotation_deg = tcp.rotation_deg;
    p.attempts = attempt;
    return p;
  }
  char buf[768];
  std::snprintf(
      buf, sizeof buf,
      "trial sampler: no start/goal pair for trial %lld in %lld draws satisfies corner RMSE %s, TCP "
      "translation %s and rotation %s with the tag detected at both ends (%lld pairs rendered). "
      "Closest pair: corner RMSE %.1f px (projected), translation %.1f mm, rotation %.1f deg; the "
      "largest corner RMSE with both tags in view was %.1f px, %.1f px with the TCP ranges met. "
      "Relax sampler.corner_rmse_px / translation_mm / rotation_deg or widen "
      "sampler.workspace.half_range",
      (long long)index, (long long)cfg.max_attempts, range_text(cr, "px").c_str(),
      range_text(cfg.translation_mm, "mm").c_str(), range_text(cfg.rotation_deg, "deg").c_str(),
      (long long)rendered, closest[0], closest[1], closest[2], max_rmse_in_view, max_rmse_tcp_ok);
  throw std::runtime_error(buf);
}

std::string survey_workspace(const TrialSamplerConfig& cfg, const deploy::SimRigConfig& trial_rig,
                             int64_t draws) {
  const deploy::SimRig rig(sampling_rig_config(trial_rig), cfg.workspace.nominal_q);
  Rng rng(mix_seed(cfg.seed, 0));
  std::vector<double> rmse, trans, rot;
  int64_t in_limits = 0, in_view = 0, all3 = 0, tcp_ok_n = 0;
  double max_rmse_tcp_ok = 0;
  for (int64_t k = 0; k < draws; ++k) {
    const auto pair = draw_endpoint_pair(rng, cfg.workspace);
    if (!pair_within_limits(pair, cfg.workspace)) continue;
    ++in_limits;
    TagCorners ca, cb;
    if (!projected_corners(rig, pair.first, ca) || !projected_corners(rig, pair.second, cb)) continue;
    ++in_view;
    const TcpError tcp = tcp_error(rig.kinematics(), pair.first, pair.second);
    const double e = corner_rmse_px(ca, cb);
    rmse.push_back(e), trans.push_back(tcp.translation_mm), rot.push_back(tcp.rotation_deg);
    const bool tcp_ok =
        cfg.translation_mm.contains(tcp.translation_mm) && cfg.rotation_deg.contains(tcp.rotation_deg);
    if (tcp_ok) ++tcp_ok_n, max_rmse_tcp_ok = std::max(max_rmse_tcp_ok, e);
    if (tcp_ok && cfg.corner_rmse_px.contains(e)) ++all3;
  }
  auto quantile = [](std::vector<double> v, double q) {
    if (v.empty()) return std::numeric_limits<double>::quiet_NaN();
    std::sort(v.begin(), v.end());
    return v[size_t(std::lround(q * double(v.size() - 1)))];
  };
  auto share = [&](const std::vector<double>& v, const Range& r) {
    int64_t n = 0;
    for (double x : v) n += r.contains(x);
    return v.empty() ? 0.0 : 100.0 * double(n) / double(v.size());
  };
  std::string o;
  char buf[512];
  std::snprintf(
      buf, sizeof buf,
      "# Trial sampler survey\n\n%lld draws, %lld inside the joint limits less the margin, %lld with the "
      "tag in view at both ends (projected; the sampler then renders and detects).\n\n"
      "| quantity | min | 5%% | median | 95%% | max | configured range | share in range |\n"
      "|---|---|---|---|---|---|---|---|\n",
      (long long)draws, (long long)in_limits, (long long)in_view);
  o += buf;
  auto row = [&](const char* name, const std::vector<double>& v, const Range& r, const char* unit) {
    std::snprintf(buf, sizeof buf, "| %s | %.1f | %.1f | %.1f | %.1f | %.1f | %s | %.2f%% |\n", name,
                  quantile(v, 0), quantile(v, 0.05), quantile(v, 0.5), quantile(v, 0.95), quantile(v, 1),
                  range_text(r, unit).c_str(), share(v, r));
    o += buf;
  };
  row("corner RMSE (px, projected)", rmse, cfg.corner_rmse_px, "px");
  row("TCP translation (mm)", trans, cfg.translation_mm, "mm");
  row("TCP rotation (deg)", rot, cfg.rotation_deg, "deg");
  std::snprintf(
      buf, sizeof buf,
      "\n%lld pairs (%.4f%% of the in-view pairs) meet the TCP ranges; the largest corner RMSE among them "
      "is %.1f px. %lld pairs (%.4f%%) meet all three ranges.\n",
      (long long)tcp_ok_n, in_view ? 100.0 * double(tcp_ok_n) / double(in_view) : 0.0, max_rmse_tcp_ok,
      (long long)all3, in_view ? 100.0 * double(all3) / double(in_view) : 0.0);
  o += buf;
  return o;
}

std::vector<TrialPair> sample_trial_pairs(const TrialSamplerConfig& cfg,
                                          const deploy::SimRigConfig& trial_rig, int64_t count) {
  const deploy::SimRigConfig rc = sampling_rig_config(trial_rig);
  const deploy::SimRig rig(rc, cfg.workspace.nominal_q);
  std::vector<TrialPair> pairs;
  for (int64_t k = 0; k < count; ++k) pairs.push_back(sample_trial_pair(cfg, rig, k));
  return pairs;
}

}  // namespace wm::train
