#include "train/vsnet_training.h"

#include <omp.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <mutex>
#include <numeric>
#include <stdexcept>

#include "core/autograd.h"
#include "core/fnv1a.h"
#include "core/ops/elementwise.h"
#include "core/ops/loss.h"
#include "core/ops/reduce.h"
#include "core/ops/shape_ops.h"
#include "core/progress.h"
#include "core/safetensors.h"
#include "deploy/sim/sim_rig.h"
#include "train/plot.h"
#include "train/vsnet_estimator.h"

namespace wm::train {

namespace fs = std::filesystem;

// ------------------------------------------------------------------------------------------------ config

namespace {

std::vector<int64_t> positive_integers(ConfigReader& r, const std::string& key, std::vector<int64_t> fallback,
                                       bool allow_empty) {
  if (!r.has(key)) return fallback;
  const std::vector<double> v = r.numbers(key);
  if (v.empty() && !allow_empty) r.fail(key, "needs at least one entry");
  std::vector<int64_t> out;
  for (double x : v) {
    if (!(x >= 1 && x <= (1 << 20)) || x != std::floor(x)) r.fail(key, "entries must be positive integers");
    out.push_back(int64_t(x));
  }
  return out;
}

nn::VsNetConfig read_vsnet_model(ConfigReader& r) {
  nn::VsNetConfig c;
  c.image_width = r.integer_in("image_width", 4, 4096, c.image_width);
  c.image_height = r.integer_in("image_height", 4, 4096, c.image_height);
  c.channels = positive_integers(r, "channels", c.channels, false);
  c.kernels = positive_integers(r, "kernels", c.kernels, false);
  c.strides = positive_integers(r, "strides", c.strides, false);
  if (r.has("pool")) {
    const std::vector<double> p = r.numbers("pool", 2);
    if (!(p[0] >= 1 && p[1] >= 1 && p[0] == std::floor(p[0]) && p[1] == std::floor(p[1])))
      r.fail("pool", "expected [rows, columns], positive integers");
    c.pool_h = int64_t(p[0]), c.pool_w = int64_t(p[1]);
  }
  c.feature_dim = r.integer_in("feature_dim", 1, 1 << 16, c.feature_dim);
  c.hidden = positive_integers(r, "hidden", c.hidden, true);
  c.fuse_difference = r.boolean("fuse_difference", c.fuse_difference);
  c.translation_unit = r.number_in("translation_unit", 1e-4, 10.0, c.translation_unit);
  try {
    c.validate();
  } catch (const std::invalid_argument& e) {
    // Name the key the check is about (VsNetConfig::validate's messages start with the field).
    const std::string what = e.what();
    const char* key = "pool";
    for (const char* k : {"kernels[", "strides[", "channels", "image size"})
      if (what.find(k) != std::string::npos) {
        key = k[0] == 'k' ? "kernels" : k[0] == 's' ? "strides" : k[0] == 'c' ? "channels" : "image_width";
        break;
      }
    r.fail(key, what);
  }
  r.finish();
  return c;
}

}  // namespace

VsNetTrainConfig load_vsnet_config(const std::string& path) {
  const nlohmann::json raw = load_config_with_base(path);
  ConfigReader root(raw, path);
  VsNetTrainConfig c;
  c.path = path;
  const std::string baseline = root.string("baseline");
  if (baseline != "vsnet")
    root.fail("baseline", "this is the VSNet-E2H trainer; the config is for '" + baseline + "'");
  root.string("description", "");  // free text for people
  c.out = root.string("out");
  ConfigReader data = root.child("data", true);
  c.raw = data.string("raw", "");
  if (data.has("mount_offset")) c.mount_offset = data.number_in("mount_offset", 0.0, 0.5);
  data.finish();
  ConfigReader model = root.child("model", true);
  c.model = read_vsnet_model(model);
  ConfigReader loss = root.child("loss", true);
  c.loss.mse = loss.choice("translation", {"smooth_l1", "mse"}, "smooth_l1") == "mse";
  c.loss.beta = loss.number_in("beta", 1e-6, 100.0, c.loss.beta);
  c.loss.lambda_t = loss.number_in("lambda_t", 0.0, 1e6, c.loss.lambda_t);
  c.loss.lambda_q = loss.number_in("lambda_q", 0.0, 1e6, c.loss.lambda_q);
  if (c.loss.lambda_t == 0 && c.loss.lambda_q == 0) loss.fail("lambda_t", "lambda_t and lambda_q are both 0");
  loss.finish();
  ConfigReader pairs = root.child("pairs", true);
  c.pairs.trajectories_per_batch =
      pairs.integer_in("trajectories_per_batch", 1, 4096, c.pairs.trajectories_per_batch);
  c.pairs.frames_per_trajectory =
      pairs.integer_in("frames_per_trajectory", 1, 4096, c.pairs.frames_per_trajectory);
  c.pairs.eval_frames = pairs.integer_in("eval_frames", 2, 4096, c.pairs.eval_frames);
  pairs.finish();
  ConfigReader optim = root.child("optim", true);
  c.optim = read_optim_config(optim);
  ConfigReader loop = root.child("train", true);
  c.loop.max_epochs = loop.integer_in("max_epochs", 1, int64_t(1) << 30, 200);
  c.loop.patience = loop.integer_in("patience", 1, int64_t(1) << 30, 20);
  c.loop.checkpoint_every_steps = loop.integer_in("checkpoint_every_steps", 1, int64_t(1) << 40, 500);
  c.loop.max_steps = loop.integer_in("max_steps", 0, int64_t(1) << 40, 0);
  c.loop.seed = uint64_t(loop.integer_in("seed", 0, int64_t(1) << 62, 0));
  c.loop.threads = int(loop.integer_in("threads", 0, 1024, 0));
  loop.finish();
  root.finish();
  c.identity = raw;
  c.identity.erase("out");
  c.identity.erase("description");
  if (c.identity.contains("data")) c.identity["data"].erase("raw");
  return c;
}

// ------------------------------------------------------------------------------------------------ labels

deploy::Pose vsnet_label(const deploy::RM75Kinematics& kin, const data::Joints& q_current,
                         const data::Joints& q_goal) {
  return kin.tool(q_current).inverse() * kin.tool(q_goal);
}

deploy::Pose dataset_flange_T_tool(const data::DatasetInfo& info, std::optional<double> configured,
                                   const std::string& raw_path, const std::string& config_path) {
  std::optional<double> recorded;
  if (info.source == "simulator") {
    nlohmann::json collect;
    try {
      collect = nlohmann::json::parse(info.config_json);
    } catch (const nlohmann::json::exception& e) {
      throw std::runtime_error(raw_path + ": the stored collection config is not valid JSON: " + e.what());
    }
    // The collector's own reading of its "rig" section (deploy::parse_sim_rig_config), defaults included.
    ConfigReader rig(collect.value("rig", nlohmann::json::object()), raw_path + " (collection config)",
                     "rig");
    recorded = deploy::parse_sim_rig_config(rig).mount_offset;
  }
  if (recorded && configured && std::abs(*recorded - *configured) > 1e-9) {
    char msg[256];
    std::snprintf(msg, sizeof msg, ": data.mount_offset is %.6g m, but %s was collected with %.6g m",
                  *configured, raw_path.c_str(), *recorded);
    throw std::runtime_error(config_path + msg);
  }
  if (!recorded && !configured)
    throw std::runtime_error(raw_path + " (source '" + info.source +
                             "') records no tool offset; give the rig's in " + config_path +
                             " as data.mount_offset (m along the flange z axis)");
  deploy::Pose m = deploy::Pose::Identity();
  m.translate(Eigen::Vector3d(0, 0, recorded ? *recorded : *configured));
  return m;
}

namespace {

// --------------------------------------------------------------------------------------------- the frames

uint64_t mix(uint64_t a, uint64_t b) {
  uint64_t z = a * 0x9e3779b97f4a7c15ULL + b + 0x632be59bd9b4e019ULL;
  z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
  z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
  return z ^ (z >> 31);
}

struct CachedTrajectory {
  int64_t index = 0;               // in the raw file
  std::vector<deploy::Pose> tool;  // base_T_tool per frame, from the logged joints
  std::vector<uint8_t> images;     // T × (3,H,W), downscaled once
  int64_t frames() const { return int64_t(tool.size()); }
};

struct FrameSet {
  std::vector<CachedTrajectory> trajectories;
  int64_t height = 0, width = 0;
  const uint8_t* image(const CachedTrajectory& t, int64_t frame) const {
    return t.images.data() + frame * 3 * height * width;
  }
};

struct FrameSize {
  int width = 0, height = 0;
};

// Decodes and downscales every frame of `indices` once (trajectories in parallel; the reader serializes
// its HDF5 calls and decodes outside its lock). Ground truth is never read.
FrameSet load_frames(const data::RawDatasetReader& reader, const std::vector<int64_t>& indices,
                     const nn::VsNetConfig& m, const deploy::RM75Kinematics& kin, FrameSize& size,
                     Progress* progress, int64_t& done) {
  FrameSet set;
  set.height = m.image_height, set.width = m.image_width;
  set.trajectories.resize(indices.size());
  std::mutex mu;
  std::string error;
  data::ReadOptions options;
  options.images = true, options.ground_truth = false;
#pragma omp parallel for schedule(dynamic, 1)
  for (size_t k = 0; k < indices.size(); ++k) {
    try {
      const data::TrajectoryRecord r = reader.read(indices[k], options);
      CachedTrajectory& t = set.trajectories[k];
      t.index = indices[k];
      if (r.frames.size() != r.q.size())
        throw std::runtime_error(reader.path() + ": trajectory " + std::to_string(indices[k]) + " has " +
                                 std::to_string(r.frames.size()) + " frames and " +
                                 std::to_string(r.q.size()) + " joint states");
      const size_t plane = size_t(3 * m.image_height * m.image_width);
      t.images.resize(plane * r.frames.size());
      for (size_t i = 0; i < r.frames.size(); ++i) {
        const cv::Mat& f = r.frames[i];
        {
          std::lock_guard<std::mutex> lock(mu);
          if (size.width == 0) size.width = f.cols, size.height = f.rows;
          if (f.cols != size.width || f.rows != size.height)
            throw std::runtime_error(reader.path() + ": trajectory " + std::to_string(indices[k]) +
                                     " frame " + std::to_string(i) + " is " + std::to_string(f.cols) + "x" +
                                     std::to_string(f.rows) + ", earlier frames " +
                                     std::to_string(size.width) + "x" + std::to_string(size.height));
        }
        const std::vector<uint8_t> small = vsnet_downscale(f, m.image_width, m.image_height);
        std::copy(small.begin(), small.end(), t.images.begin() + std::ptrdiff_t(i * plane));
        t.tool.push_back(kin.tool(r.q[i]));
      }
      std::lock_guard<std::mutex> lock(mu);
      ++done;
      if (progress) progress->update(done);
    } catch (const std::exception& e) {
      std::lock_guard<std::mutex> lock(mu);
      if (error.empty()) error = e.what();
    }
  }
  if (!error.empty()) throw std::runtime_error(error);
  return set;
}

// ------------------------------------------------------------------------------------------ pairs, losses

struct PairBatch {
  std::vector<int64_t> current, goal;  // rows of the feature matrix
  std::vector<float> t, q;             // labels: (P,3) in translation units, (P,4) unit quaternion w ≥ 0
  std::vector<deploy::Pose> poses;     // the labels as poses (metres)
};

void add_pair(PairBatch& b, int64_t row_a, int64_t row_b, const deploy::Pose& label, double unit) {
  b.current.push_back(row_a), b.goal.push_back(row_b);
  for (int c = 0; c < 3; ++c) b.t.push_back(float(label.translation()[c] / unit));
  Eigen::Quaterniond q(label.linear());
  if (q.w() < 0) q.coeffs() = -q.coeffs();
  b.q.insert(b.q.end(), {float(q.w()), float(q.x()), float(q.y()), float(q.z())});
  b.poses.push_back(label);
}

struct LossTerms {
  Tensor total, translation, rotation;
};

// out: (P,3) and (P,4) predictions; labels t (P,3), q (P,4).
LossTerms pair_loss(const nn::VsNetOutput& out, const PairBatch& b, const VsNetLossConfig& cfg) {
  const int64_t P = int64_t(b.current.size());
  const Tensor t = Tensor::from_floats(b.t, {P, 3}), q = Tensor::from_floats(b.q, {P, 4});
  LossTerms l;
  l.translation = cfg.mse ? mse_loss(out.t, t) : smooth_l1_loss(out.t, t, cfg.beta);
  l.rotation = rsub(1.0, mean(abs(sum(mul(out.q, q), {1}))));  // 1 − mean |⟨q̂, q⟩|
  l.total = add(mul(l.translation, cfg.lambda_t), mul(l.rotation, cfg.lambda_q));
  return l;
}

// Evenly spaced frames of a trajectory (at most n, distinct, first and last included).
std::vector<int64_t> spaced_frames(int64_t frames, int64_t n) {
  std::vector<int64_t> out;
  if (frames <= 0) return out;
  n = std::min(n, frames);
  for (int64_t k = 0; k < n; ++k) {
    const int64_t f = n == 1 ? 0 : int64_t(std::llround(double(k) * double(frames - 1) / double(n - 1)));
    if (out.empty() || out.back() != f) out.push_back(f);
  }
  return out;
}

struct Stats {
  std::vector<double> t_mm, r_deg, id_t_mm, id_r_deg;
  double loss_t = 0, loss_q = 0;  // sums weighted by pair count
  int64_t pairs = 0;
};

double mean_of(const std::vector<double>& v) {
  return v.empty() ? 0.0 : std::accumulate(v.begin(), v.end(), 0.0) / double(v.size());
}
double quantile(std::vector<double> v, double p) {
  if (v.empty()) return 0.0;
  std::sort(v.begin(), v.end());
  const double pos = p * double(v.size() - 1);
  const size_t lo = size_t(std::floor(pos)), hi = std::min(v.size() - 1, lo + 1);
  return v[lo] + (pos - double(lo)) * (v[hi] - v[lo]);
}
nlohmann::json summary(const std::vector<double>& v) {
  return {{"mean", mean_of(v)}, {"median", quantile(v, 0.5)}, {"p90", quantile(v, 0.9)}};
}

// The trunk features of `frames` of a trajectory, (n,F), in chunks (no tape).
Tensor frame_features(const nn::VsNet& net, const FrameSet& set, const CachedTrajectory& t,
                      const std::vector<int64_t>& frames) {
  constexpr size_t kChunk = 64;
  std::vector<Tensor> parts;
  for (size_t s = 0; s < frames.size(); s += kChunk) {
    std::vector<const uint8_t*> images;
    for (size_t i = s; i < std::min(frames.size(), s + kChunk); ++i)
      images.push_back(set.image(t, frames[i]));
    parts.push_back(net.features(nn::vsnet_input(images, set.height, set.width)));  // (n_chunk,F)
  }
  return parts.size() == 1 ? parts[0] : concat(parts, 0);
}

// Evaluates ordered pairs (a, b) of each trajectory, given as frame indices, with their loss terms.
enum class PairSet { kGrid, kToFinal };

void evaluate_pairs(const nn::VsNet& net, const FrameSet& set, PairSet which, int64_t eval_frames,
                    const VsNetLossConfig& loss, Stats& st) {
  NoGradGuard no_grad;
  const double unit = net.cfg.translation_unit;
  for (const CachedTrajectory& t : set.trajectories) {
    const int64_t T = t.frames();
    if (T < 2) continue;
    std::vector<int64_t> frames;
    PairBatch b;
    if (which == PairSet::kGrid) {
      frames = spaced_frames(T, eval_frames);
      for (size_t a = 0; a < frames.size(); ++a)
        for (size_t c = 0; c < frames.size(); ++c)
          if (a != c)
            add_pair(b, int64_t(a), int64_t(c),
                     t.tool[size_t(frames[a])].inverse() * t.tool[size_t(frames[c])], unit);
    } else {
      frames.resize(size_t(T));
      std::iota(frames.begin(), frames.end(), int64_t(0));
      for (int64_t a = 0; a + 1 < T; ++a)
        add_pair(b, a, T - 1, t.tool[size_t(a)].inverse() * t.tool[size_t(T - 1)], unit);
    }
    const Tensor F = frame_features(net, set, t, frames);  // (n,F)
    const nn::VsNetOutput o =
        net.head(index_select(F, 0, Index(b.current)), index_select(F, 0, Index(b.goal)));
    const LossTerms l = pair_loss(o, b, loss);
    const int64_t P = int64_t(b.current.size());
    st.loss_t += l.translation.item() * double(P), st.loss_q += l.rotation.item() * double(P);
    st.pairs += P;
    const std::vector<double> pt = o.t.to_vector(), pq = o.q.to_vector();
    for (int64_t p = 0; p < P; ++p) {
      const PoseError e =
          pose_error(vsnet_pose(&pt[size_t(3 * p)], &pq[size_t(4 * p)], unit), b.poses[size_t(p)]);
      const PoseError id = pose_error(deploy::Pose::Identity(), b.poses[size_t(p)]);
      st.t_mm.push_back(e.translation_mm), st.r_deg.push_back(e.rotation_deg);
      st.id_t_mm.push_back(id.translation_mm), st.id_r_deg.push_back(id.rotation_deg);
    }
  }
}

// Evaluation only, never a loss: every frame against the trajectory's recorded goal image, labelled with
// the simulator's goal joint state from the evaluation-only ground-truth group. This is the pairing the
// runtime sees (the goal image captured after settling at the goal). False when a trajectory has no
// ground truth (an imported real-robot dataset).
bool evaluate_to_goal_image(const nn::VsNet& net, const data::RawDatasetReader& reader, const FrameSet& set,
                            const deploy::RM75Kinematics& kin, const VsNetLossConfig& loss, Stats& st) {
  for (const CachedTrajectory& t : set.trajectories)
    if (!reader.has_ground_truth(t.index)) return false;
  NoGradGuard no_grad;
  const double unit = net.cfg.translation_unit;
  data::ReadOptions options;
  options.images = true, options.ground_truth = true, options.ground_truth_images = false;
  for (const CachedTrajectory& t : set.trajectories) {
    const int64_t T = t.frames();
    if (T == 0) continue;
    const data::TrajectoryRecord r = reader.read(t.index, options);
    const deploy::Pose goal = kin.tool(r.ground_truth->goal_q);
    const std::vector<uint8_t> g = vsnet_downscale(r.goal_rgb, set.width, set.height);
    std::vector<int64_t> frames(static_cast<size_t>(T));
    std::iota(frames.begin(), frames.end(), int64_t(0));
    const Tensor F = concat({frame_features(net, set, t, frames),
                             net.features(nn::vsnet_input({g.data()}, set.height, set.width))},
                            0);  // (T+1,F): the frames, then the goal image
    PairBatch b;
    for (int64_t a = 0; a < T; ++a) add_pair(b, a, T, t.tool[size_t(a)].inverse() * goal, unit);
    const nn::VsNetOutput o =
        net.head(index_select(F, 0, Index(b.current)), index_select(F, 0, Index(b.goal)));
    const LossTerms l = pair_loss(o, b, loss);
    st.loss_t += l.translation.item() * double(T), st.loss_q += l.rotation.item() * double(T);
    st.pairs += T;
    const std::vector<double> pt = o.t.to_vector(), pq = o.q.to_vector();
    for (int64_t p = 0; p < T; ++p) {
      const PoseError e =
          pose_error(vsnet_pose(&pt[size_t(3 * p)], &pq[size_t(4 * p)], unit), b.poses[size_t(p)]);
      const PoseError id = pose_error(deploy::Pose::Identity(), b.poses[size_t(p)]);
      st.t_mm.push_back(e.translation_mm), st.r_deg.push_back(e.rotation_deg);
      st.id_t_mm.push_back(id.translation_mm), st.id_r_deg.push_back(id.rotation_deg);
    }
  }
  return true;
}

nlohmann::json stats_json(const Stats& s) {
  return {{"pairs", s.pairs},
          {"loss_translation", s.pairs ? s.loss_t / double(s.pairs) : 0.0},
          {"loss_rotation", s.pairs ? s.loss_q / double(s.pairs) : 0.0},
          {"translation_mm", summary(s.t_mm)},
          {"rotation_deg", summary(s.r_deg)},
          {"identity_translation_mm", summary(s.id_t_mm)},
          {"identity_rotation_deg", summary(s.id_r_deg)}};
}

// ------------------------------------------------------------------------------------------------- task

class VsNetTask : public TrainingTask {
 public:
  VsNetTask(nn::VsNet& net, const FrameSet& train, const FrameSet& val, const VsNetTrainConfig& cfg)
      : net_(net), train_(train), val_(val), cfg_(cfg) {}
  nn::Module& trained_module() override { return net_; }
  int64_t batches_per_epoch() const override {
    const int64_t n = int64_t(train_.trajectories.size()), g = cfg_.pairs.trajectories_per_batch;
    return (n + g - 1) / g;
  }

  Tensor loss(int64_t epoch, int64_t i, Scalars& terms) override {
    // The epoch's trajectory order and each trajectory's frames are functions of (seed, epoch): an exact
    // resume draws the same batches.
    const int64_t n = int64_t(train_.trajectories.size());
    std::vector<int64_t> order(static_cast<size_t>(n));
    std::iota(order.begin(), order.end(), int64_t(0));
    Rng rng(mix(cfg_.loop.seed, uint64_t(epoch)));
    for (int64_t k = n - 1; k > 0; --k)
      std::swap(order[size_t(k)], order[size_t(rng.below(uint64_t(k + 1)))]);
    const int64_t g = cfg_.pairs.trajectories_per_batch, first = i * g, last = std::min(n, first + g);
    std::vector<const uint8_t*> images;
    PairBatch b;
    const double unit = net_.cfg.translation_unit;
    for (int64_t k = first; k < last; ++k) {
      const CachedTrajectory& t = train_.trajectories[size_t(order[size_t(k)])];
      const int64_t T = t.frames();
      if (T == 0) continue;
      std::vector<int64_t> pool(static_cast<size_t>(T));
      std::iota(pool.begin(), pool.end(), int64_t(0));
      Rng pick(mix(mix(cfg_.loop.seed ^ 0x7f4a7c159e3779b9ULL, uint64_t(epoch)), uint64_t(t.index)));
      const int64_t m = std::min(T, cfg_.pairs.frames_per_trajectory);
      for (int64_t s = 0; s < m; ++s)
        std::swap(pool[size_t(s)], pool[size_t(s + int64_t(pick.below(uint64_t(T - s))))]);
      const int64_t base = int64_t(images.size());
      for (int64_t s = 0; s < m; ++s) images.push_back(train_.image(t, pool[size_t(s)]));
      for (int64_t a = 0; a < m; ++a)
        for (int64_t c = 0; c < m; ++c)
          add_pair(b, base + a, base + c,
                   t.tool[size_t(pool[size_t(a)])].inverse() * t.tool[size_t(pool[size_t(c)])], unit);
    }
    const Tensor x = nn::vsnet_input(images, train_.height, train_.width);  // (N,3,H,W)
    const Tensor F = net_.features(x);                                      // (N,F)
    const nn::VsNetOutput o =
        net_.head(index_select(F, 0, Index(b.current)), index_select(F, 0, Index(b.goal)));
    const LossTerms l = pair_loss(o, b, cfg_.loss);
    terms = {{"loss_translation", l.translation.item()}, {"loss_rotation", l.rotation.item()}};
    return l.total;
  }

  double validate(Scalars& out) override {
    Stats s;
    evaluate_pairs(net_, val_, PairSet::kGrid, cfg_.pairs.eval_frames, cfg_.loss, s);
    if (s.pairs == 0) throw std::runtime_error("the validation split has no trajectory with two frames");
    const double lt = s.loss_t / double(s.pairs), lq = s.loss_q / double(s.pairs);
    out = {{"loss_translation", lt},
           {"loss_rotation", lq},
           {"translation_mm", mean_of(s.t_mm)},
           {"rotation_deg", mean_of(s.r_deg)}};
    return cfg_.loss.lambda_t * lt + cfg_.loss.lambda_q * lq;
  }

 private:
  nn::VsNet& net_;
  const FrameSet &train_, &val_;
  const VsNetTrainConfig& cfg_;
};

nlohmann::json pose_rows(const deploy::Pose& p) {
  nlohmann::json rows = nlohmann::json::array();
  for (int r = 0; r < 4; ++r) rows.push_back({p(r, 0), p(r, 1), p(r, 2), p(r, 3)});
  return rows;
}

std::string report_markdown(const nlohmann::json& r) {
  std::string md = "# VSNet-E2H: relative TCP pose on the " + r["split"].get<std::string>() + " split\n\n";
  char line[512];
  std::snprintf(line, sizeof line,
                "Weights `%s`, raw dataset `%s` (%lld test trajectories), config `%s`.\n\n",
                r["weights"].get<std::string>().c_str(), r["raw"].get<std::string>().c_str(),
                (long long)r["trajectories"].get<int64_t>(), r["config"].get<std::string>().c_str());
  md += line;
  md +=
      "Labels: tool(q_i)⁻¹ · tool(q_j) from the logged joints (forward kinematics). \"identity\" is the "
      "error "
      "of predicting no motion (the size of the labels).\n\n"
      "| pairs | n | translation mm (mean / median / p90) | rotation deg (mean / median / p90) | identity "
      "translation mm (mean) | identity rotation deg (mean) |\n|---|---|---|---|---|---|\n";
  for (const char* key : {"to_final", "grid", "to_goal_image"}) {
    if (!r.contains(key)) continue;
    const nlohmann::json& s = r[key];
    std::snprintf(line, sizeof line,
                  "| %s | %lld | %.1f / %.1f / %.1f | %.2f / %.2f / %.2f | %.1f | %.2f |\n", key,
                  (long long)s["pairs"].get<int64_t>(), s["translation_mm"]["mean"].get<double>(),
                  s["translation_mm"]["median"].get<double>(), s["translation_mm"]["p90"].get<double>(),
                  s["rotation_deg"]["mean"].get<double>(), s["rotation_deg"]["median"].get<double>(),
                  s["rotation_deg"]["p90"].get<double>(), s["identity_translation_mm"]["mean"].get<double>(),
                  s["identity_rotation_deg"]["mean"].get<double>());
    md += line;
  }
  md +=
      "\n`to_final`: every frame i against the trajectory's last frame j (the runtime case: a current image "
      "against an image near the goal). `grid`: every ordered pair of " +
      std::to_string(r["eval_frames"].get<int64_t>()) + " evenly spaced frames." +
      (r.contains("to_goal_image")
           ? " `to_goal_image` (evaluation only): every frame against the trajectory's recorded goal image, "
             "labelled with the simulator's goal joint state from the ground-truth group, which no training "
             "loss sees."
           : "") +
      "\n\n";
  const nlohmann::json& t = r["training"];
  std::snprintf(
      line, sizeof line,
      "Training: %lld steps, %lld epochs, best validation epoch %lld (%s weights), stopped: %s; %lld "
      "parameters.\n",
      (long long)t["steps"].get<int64_t>(), (long long)t["epochs"].get<int64_t>(),
      (long long)t["best_epoch"].get<int64_t>() + 1, t["weights"].get<std::string>().c_str(),
      t["stop_reason"].get<std::string>().c_str(), (long long)t["parameters"].get<int64_t>());
  md += line;
  return md;
}

}  // namespace

// ---------------------------------------------------------------------------------------------- training

VsNetRunResult train_vsnet(const VsNetTrainConfig& cfg, const VsNetRunOptions& run) {
  const auto t0 = std::chrono::steady_clock::now();
  if (cfg.loop.threads > 0) omp_set_num_threads(cfg.loop.threads);
  const std::string raw = run.raw.empty() ? cfg.raw : run.raw;
  if (raw.empty()) throw std::runtime_error(cfg.path + ": no data.raw in the config and no --raw given");
  VsNetRunResult result;
  result.run_dir = run.out.empty() ? cfg.out : run.out;
  if (result.run_dir.empty())
    throw std::runtime_error(cfg.path + ": no out in the config and no --out given");
  const auto reader = data::RawDatasetReader::open(raw);
  const data::DatasetInfo& info = reader->info();
  const data::Split& split = info.split;
  if (split.train.empty() || split.val.empty() || split.test.empty())
    throw std::runtime_error(raw +
                             ": VSNet needs training, validation and test trajectories; the split has " +
                             std::to_string(split.train.size()) + ", " + std::to_string(split.val.size()) +
                             " and " + std::to_string(split.test.size()));
  const deploy::Pose flange_T_tool = dataset_flange_T_tool(info, cfg.mount_offset, raw, cfg.path);
  const deploy::RM75Kinematics kin(flange_T_tool);

  // What the run depends on besides its config: the collection (config text, size, split) and the labels'
  // tool offset. A resume against another dataset is refused.
  Fnv1a64 collection;
  collection.add(info.config_json.data(), info.config_json.size());
  Fnv1a64 split_hash;
  split_hash.add_elements(split.train), split_hash.add_elements(split.val),
      split_hash.add_elements(split.test);
  const nlohmann::json fingerprint = {{"collection_config", collection.hex()},
                                      {"source", info.source},
                                      {"trajectories", reader->size()},
                                      {"split", split_hash.hex()},
                                      {"flange_T_tool", pose_rows(flange_T_tool)}};

  std::unique_ptr<Progress> progress;
  const int64_t total = int64_t(split.train.size() + split.val.size() + split.test.size());
  if (run.show_progress) progress = std::make_unique<Progress>("vsnet load", total, "traj");
  int64_t done = 0;
  FrameSize size;
  const FrameSet train = load_frames(*reader, split.train, cfg.model, kin, size, progress.get(), done);
  const FrameSet val = load_frames(*reader, split.val, cfg.model, kin, size, progress.get(), done);
  const FrameSet test = load_frames(*reader, split.test, cfg.model, kin, size, progress.get(), done);
  int64_t train_frames = 0;
  for (const auto& t : train.trajectories) train_frames += t.frames();
  if (progress) progress->finish(std::to_string(train_frames) + " training frames");

  nn::VsNet net(cfg.model, cfg.loop.seed);
  VsNetTask task(net, train, val, cfg);
  TrainerOptions o;
  o.optim = cfg.optim, o.loop = cfg.loop;
  o.run_dir = result.run_dir;
  o.resume = run.resume;
  o.stage = "vsnet";
  o.config = cfg.identity;
  o.fingerprint = fingerprint;
  o.stop = run.stop;
  o.show_progress = run.show_progress;
  if (run.show_progress)
    std::fprintf(stderr,
                 "vsnet: %lld parameters; %zu training trajectories (%lld frames, %lld batches/epoch), %zu "
                 "validation, %zu test; frames %dx%d -> %lldx%lld\n",
                 (long long)net.num_parameters(), train.trajectories.size(), (long long)train_frames,
                 (long long)task.batches_per_epoch(), val.trajectories.size(), test.trajectories.size(),
                 size.width, size.height, (long long)cfg.model.image_width,
                 (long long)cfg.model.image_height);
  result.train = run_training(task, o);
  plot_training_curves((fs::path(o.run_dir) / "metrics.jsonl").string(),
                       (fs::path(o.run_dir) / "curves.png").string(), "VSNet-E2H: " + cfg.path);
  if (result.train.interrupted) {
    result.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    return result;
  }

  // The best validation weights (the final ones when no epoch finished, e.g. a max_steps cut).
  const std::string best = (fs::path(o.run_dir) / "best.safetensors").string();
  std::string which = "final";
  if (fs::exists(best)) {
    const SafetensorsFile f = load_safetensors(best);
    const CheckpointMeta meta = read_checkpoint_meta(f.metadata, best);
    if (meta.stage != "vsnet")
      throw std::runtime_error(best + ": " + meta.stage + " weights, expected vsnet");
    if (meta.config != cfg.identity)
      throw std::runtime_error(best + ": written by a run with another config");
    check_fingerprint(meta.fingerprint, fingerprint, best);
    load_into(f, net.state_dict(), true, best);
    which = "best";
  }
  net.eval();
  VsNetWeightsInfo w;
  w.model = cfg.model;
  w.frame_width = size.width, w.frame_height = size.height;
  w.flange_T_tool = flange_T_tool;
  w.config = cfg.identity;
  w.dataset = fingerprint;
  w.dataset["raw"] = raw;
  w.training = {{"steps", result.train.steps},
                {"epochs", result.train.epochs},
                {"best_epoch", result.train.best_epoch},
                {"stop_reason", result.train.stop_reason},
                {"weights", which},
                {"parameters", net.num_parameters()}};
  result.weights = (fs::path(o.run_dir) / "vsnet.safetensors").string();
  save_vsnet_weights(result.weights, net, w);

  Stats to_final, grid;
  evaluate_pairs(net, test, PairSet::kToFinal, cfg.pairs.eval_frames, cfg.loss, to_final);
  evaluate_pairs(net, test, PairSet::kGrid, cfg.pairs.eval_frames, cfg.loss, grid);
  Stats to_goal;
  const bool with_goal = evaluate_to_goal_image(net, *reader, test, kin, cfg.loss, to_goal);
  result.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  nlohmann::json report = {{"split", "test"},
                           {"trajectories", int64_t(test.trajectories.size())},
                           {"weights", result.weights},
                           {"raw", raw},
                           {"config", cfg.path},
                           {"eval_frames", cfg.pairs.eval_frames},
                           {"to_final", stats_json(to_final)},
                           {"grid", stats_json(grid)},
                           {"training", w.training},
                           {"seconds", result.seconds}};
  if (with_goal) report["to_goal_image"] = stats_json(to_goal);
  write_text_atomic((fs::path(o.run_dir) / "report.json").string(), report.dump(2) + "\n");
  write_text_atomic((fs::path(o.run_dir) / "report.md").string(), report_markdown(report));
  result.report = report;
  return result;
}

}  // namespace wm::train
