#include "train/windows.h"

#include <algorithm>
#include <cmath>
#include <map>
#include <stdexcept>
#include <string>

#if defined(__F16C__)
#include <immintrin.h>
#endif

#include "core/rng.h"
#include "core/safetensors.h"

namespace wm::train {

namespace {

constexpr int kJoints = 7;

// float16 bits → float32, n values.
void widen_half(const uint16_t* src, float* dst, int64_t n) {
  int64_t i = 0;
#if defined(__F16C__)
  for (; i + 8 <= n; i += 8)
    _mm256_storeu_ps(dst + i, _mm256_cvtph_ps(_mm_loadu_si128(reinterpret_cast<const __m128i*>(src + i))));
#endif
  for (; i < n; ++i) dst[i] = half_to_float(src[i]);
}

// One (C,S,S) float16 plane set → float32, its content translated by (sx, sy) cells:
// dst[c, y, x] = src[c, y − sy, x − sx], zero where that falls outside.
void widen_shifted(const uint16_t* src, float* dst, int64_t C, int64_t S, int sx, int sy) {
  if (sx == 0 && sy == 0) return widen_half(src, dst, C * S * S);
  const int64_t x0 = std::max<int64_t>(0, sx),
                x1 = std::min<int64_t>(S, S + sx);  // dst columns with a source
  for (int64_t c = 0; c < C; ++c)
    for (int64_t y = 0; y < S; ++y) {
      float* row = dst + (c * S + y) * S;
      const int64_t ys = y - sy;
      if (ys < 0 || ys >= S || x1 <= x0) {
        std::fill(row, row + S, 0.f);
        continue;
      }
      std::fill(row, row + x0, 0.f);
      widen_half(src + (c * S + ys) * S + (x0 - sx), row + x0, x1 - x0);
      std::fill(row + x1, row + S, 0.f);
    }
}

uint64_t mix(uint64_t a, uint64_t b) {
  uint64_t z = a * 0x9e3779b97f4a7c15ULL + b + 0x632be59bd9b4e019ULL;
  z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
  z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
  return z ^ (z >> 31);
}

// e − e_goal in σ units; the rotation component re-wrapped to (−π, π].
float relative_label(float e, float e_goal, int component, const std::array<double, 4>& sigma) {
  double d = double(e) - double(e_goal);
  if (component == 3 && e_goal != 0) {
    const double kPi = 3.14159265358979323846;
    double r = d * sigma[3];
    r = std::remainder(r, 2 * kPi);
    if (r <= -kPi) r += 2 * kPi;
    d = r / sigma[3];
  }
  return float(d);
}

}  // namespace

ModelData ModelData::from_features(const data::FeatureTrajectory& f, int64_t index, ActionSource action,
                                   const std::array<double, 4>& sigma) {
  const int64_t T = f.frames;
  const std::string where = "trajectory " + std::to_string(index);
  if (T < 2)
    throw std::runtime_error(where + ": " + std::to_string(T) + " frames; a window needs at least 2");
  if (int64_t(f.q.size()) != T || int64_t(f.dq.size()) != T || int64_t(f.dt.size()) != T ||
      int64_t(f.e.size()) != T || int64_t(f.valid.size()) != T || f.inputs.empty() ||
      f.inputs.size() % size_t(T) != 0 || f.goal_input.size() * size_t(T) != f.inputs.size())
    throw std::runtime_error(where + ": per-frame arrays disagree with frames = " + std::to_string(T));
  ModelData d;
  d.index = index, d.frames = T;
  d.goal_input = f.goal_input;
  d.inputs = f.inputs;
  d.q.resize(T * kJoints), d.a_prev.assign(T * kJoints, 0.f), d.dt.resize(T), d.e.assign(T * 4, 0.f);
  d.valid = f.valid;
  for (int64_t k = 0; k < T; ++k) {
    if (!(f.dt[k] > 0)) throw std::runtime_error(where + ": dt[" + std::to_string(k) + "] is not positive");
    d.dt[k] = float(f.dt[k]);
    for (int j = 0; j < kJoints; ++j) {
      d.q[k * kJoints + j] = float(f.q[k][j]);
      if (k > 0)
        d.a_prev[k * kJoints + j] = action == ActionSource::kFiniteDifference
                                        ? float((f.q[k][j] - f.q[k - 1][j]) / f.dt[k])
                                        : float(f.dq[k - 1][j]);
    }
    if (d.valid[k])
      for (int c = 0; c < 4; ++c) d.e[k * 4 + c] = float(f.e[k][c] / sigma[c]);
  }
  return d;
}

TrajectorySet TrajectorySet::load(const data::FeatureDatasetReader& reader,
                                  const std::vector<int64_t>& indices, ActionSource action) {
  const data::FeatureInfo& info = reader.info();
  if (!info.has_sigma)
    throw std::runtime_error("the feature file has no σ: labeling did not finish (run wmvs label --resume)");
  TrajectorySet set;
  set.sigma = info.sigma;
  set.channels = int64_t(info.channel_map.components.size() / std::max(info.channel_map.dim, 1)) + 1;
  set.size = 32;
  if (info.frame_width > 0 && info.frame_height > 0)
    set.cell_label = {double(info.frame_width) / double(set.size) / info.intrinsics[0] / info.sigma[0],
                      double(info.frame_height) / double(set.size) / info.intrinsics[1] / info.sigma[1]};
  for (int64_t i : indices) {
    if (i < 0 || i >= reader.size())
      throw std::runtime_error("trajectory " + std::to_string(i) +
                               " is listed in the split but the file has " + std::to_string(reader.size()));
    set.trajectories.push_back(ModelData::from_features(reader.read(i), i, action, set.sigma));
    const ModelData& d = set.trajectories.back();
    if (int64_t(d.goal_input.size()) != set.channels * set.size * set.size)
      throw std::runtime_error("trajectory " + std::to_string(i) + ": goal input has " +
                               std::to_string(d.goal_input.size()) + " values, expected (" +
                               std::to_string(set.channels) + ",32,32)");
  }
  return set;
}

int64_t TrajectorySet::frame_count() const {
  int64_t n = 0;
  for (const ModelData& d : trajectories) n += d.frames;
  return n;
}

std::vector<WindowRef> TrajectorySet::all_windows() const {
  std::vector<WindowRef> w;
  for (size_t i = 0; i < trajectories.size(); ++i)
    for (int64_t t = 0; t + 1 < trajectories[i].frames; ++t) w.push_back({int32_t(i), int32_t(t)});
  return w;
}

WindowBatch make_batch(const TrajectorySet& set, const std::vector<WindowRef>& windows, int history,
                       bool with_images) {
  if (windows.empty()) throw std::invalid_argument("make_batch: no windows");
  WindowBatch b;
  b.B = int64_t(windows.size()), b.L = history + 1;
  b.windows = windows;
  const int64_t B = b.B, L = b.L, C = set.channels, S = set.size, plane = C * S * S;
  // Distinct (trajectory, frame, shift) in first-use order, then distinct goals: the row numbering is
  // deterministic.
  using Key = std::array<int32_t, 4>;  // trajectory, frame (goal: −1 or the hindsight frame), shift x, y
  std::map<Key, int64_t> frame_row, goal_row;
  std::vector<Key> frame_list, goal_list;
  std::vector<int64_t> token_rows(B * (L + 1)), goal_rows(B);
  for (int64_t s = 0; s < B; ++s) {
    const WindowRef w = windows[s];
    for (int64_t j = 0; j <= L; ++j) {
      const int32_t k = int32_t(std::max<int64_t>(0, w.t - history + j));
      const Key key{w.traj, k, w.shift_x, w.shift_y};
      auto [it, inserted] = frame_row.try_emplace(key, int64_t(frame_list.size()));
      if (inserted) frame_list.push_back(key);
      token_rows[s * (L + 1) + j] = it->second;
    }
  }
  for (int64_t s = 0; s < B; ++s) {
    const WindowRef& w = windows[s];
    if ((w.shift_x || w.shift_y || w.goal_shift_x || w.goal_shift_y) && set.cell_label[0] == 0)
      throw std::invalid_argument("make_batch: shifted window but the feature file records no frame size");
    const Key key{w.traj, w.goal, w.goal_shift_x, w.goal_shift_y};
    auto [it, inserted] = goal_row.try_emplace(key, int64_t(frame_list.size() + goal_list.size()));
    if (inserted) goal_list.push_back(key);
    goal_rows[s] = it->second;
  }
  const int64_t U = int64_t(frame_list.size() + goal_list.size());
  if (with_images) b.images = Tensor::empty({U, C, S, S});
  float* img = with_images ? b.images.data<float>() : nullptr;
  for (size_t r = 0; with_images && r < frame_list.size(); ++r) {
    const Key& k = frame_list[r];
    const ModelData& d = set.trajectories[k[0]];
    widen_shifted(d.inputs.data() + int64_t(k[1]) * plane, img + int64_t(r) * plane, C, S, k[2], k[3]);
  }
  for (size_t g = 0; with_images && g < goal_list.size(); ++g) {
    const Key& k = goal_list[g];
    const ModelData& d = set.trajectories[k[0]];
    const uint16_t* src = k[1] < 0 ? d.goal_input.data() : d.inputs.data() + int64_t(k[1]) * plane;
    widen_shifted(src, img + int64_t(frame_list.size() + g) * plane, C, S, k[2], k[3]);
  }
  b.token_rows = Index(std::move(token_rows));
  b.goal_rows = Index(std::move(goal_rows));

  b.q = Tensor::empty({B, L + 1, kJoints}), b.a_prev = Tensor::empty({B, L + 1, kJoints});
  b.dt = Tensor::empty({B, L + 1, 1});
  b.q_t = Tensor::empty({B, kJoints}), b.a_t = Tensor::empty({B, kJoints}), b.dt_t = Tensor::empty({B, 1});
  b.e_t = Tensor::empty({B, 4}), b.e_tp1 = Tensor::empty({B, 4});
  b.m_t = Tensor::empty({B, 1}), b.m_tp1 = Tensor::empty({B, 1});
  float *q = b.q.data<float>(), *ap = b.a_prev.data<float>(), *dt = b.dt.data<float>();
  for (int64_t s = 0; s < B; ++s) {
    const WindowRef w = windows[s];
    const ModelData& d = set.trajectories[w.traj];
    if (w.t < 0 || w.t + 1 >= d.frames)
      throw std::invalid_argument("make_batch: window t = " + std::to_string(w.t) + " outside 0.." +
                                  std::to_string(d.frames - 2));
    for (int64_t j = 0; j <= L; ++j) {
      const int64_t k_raw = w.t - history + j, k = std::max<int64_t>(0, k_raw);
      const int64_t o = (s * (L + 1) + j);
      for (int c = 0; c < kJoints; ++c) {
        q[o * kJoints + c] = d.q[k * kJoints + c];
        // A repeated frame 0 stands for "no history yet": no action led into it.
        ap[o * kJoints + c] = k_raw > 0 ? d.a_prev[k * kJoints + c] : 0.f;
      }
      dt[o] = d.dt[k];
    }
    const int64_t t = w.t;
    for (int c = 0; c < kJoints; ++c) {
      b.q_t.data<float>()[s * kJoints + c] = d.q[t * kJoints + c];
      b.a_t.data<float>()[s * kJoints + c] = d.a_prev[(t + 1) * kJoints + c];
    }
    b.dt_t.data<float>()[s] = d.dt[t + 1];
    bool goal_valid = true;
    float e_goal[4] = {0, 0, 0, 0};
    if (w.goal >= 0) {
      if (w.goal >= d.frames)
        throw std::invalid_argument("make_batch: hindsight goal frame outside the trajectory");
      goal_valid = d.valid[w.goal] != 0;
      for (int c = 0; c < 4; ++c) e_goal[c] = d.e[w.goal * 4 + c];
    }
    const float moved[2] = {float((w.shift_x - w.goal_shift_x) * set.cell_label[0]),
                            float((w.shift_y - w.goal_shift_y) * set.cell_label[1])};
    const bool valid_t = d.valid[t] && goal_valid, valid_tp1 = d.valid[t + 1] && goal_valid;
    for (int c = 0; c < 4; ++c) {
      float& cur = b.e_t.data<float>()[s * 4 + c];
      float& next = b.e_tp1.data<float>()[s * 4 + c];
      cur = relative_label(d.e[t * 4 + c], e_goal[c], c, set.sigma);
      next = relative_label(d.e[(t + 1) * 4 + c], e_goal[c], c, set.sigma);
      if (c < 2) {
        if (valid_t) cur += moved[c];
        if (valid_tp1) next += moved[c];
      }
    }
    b.m_t.data<float>()[s] = valid_t ? 1.f : 0.f;
    b.m_tp1.data<float>()[s] = valid_tp1 ? 1.f : 0.f;
  }
  return b;
}

std::vector<std::vector<WindowRef>> epoch_batches(const TrajectorySet& set, int64_t batch, int64_t run,
                                                  uint64_t seed, int64_t epoch, double hindsight_probability,
                                                  int shift_cells) {
  if (shift_cells < 0 || shift_cells > 16)
    throw std::invalid_argument("epoch_batches: shift_cells must lie in 0..16, got " +
                                std::to_string(shift_cells));
  if (shift_cells > 0 && set.cell_label[0] == 0)
    throw std::runtime_error(
        "shift augmentation needs the frame size the feature file records (attributes frame_width, "
        "frame_height); this file predates them: label it again");
  Rng rng(mix(seed, uint64_t(epoch)));
  auto draw_shift = [&]() { return int8_t(int64_t(rng.below(uint64_t(2 * shift_cells + 1))) - shift_cells); };
  std::vector<std::vector<WindowRef>> runs;
  for (size_t i = 0; i < set.trajectories.size(); ++i) {
    const int64_t n = set.trajectories[i].frames - 1;  // windows t = 0 … T−2
    const int64_t phase = int64_t(rng.below(uint64_t(run)));
    std::vector<int32_t> valid_frames;
    if (hindsight_probability > 0)
      for (int64_t k = 0; k < set.trajectories[i].frames; ++k)
        if (set.trajectories[i].valid[k]) valid_frames.push_back(int32_t(k));
    for (int64_t start = -phase; start < n; start += run) {
      int32_t goal = -1;
      if (hindsight_probability > 0 && !valid_frames.empty() && rng.uniform() < hindsight_probability)
        goal = valid_frames[rng.below(valid_frames.size())];
      WindowRef proto{int32_t(i), 0, goal};
      if (shift_cells > 0) {
        proto.shift_x = draw_shift(), proto.shift_y = draw_shift();
        proto.goal_shift_x = draw_shift(), proto.goal_shift_y = draw_shift();
      }
      std::vector<WindowRef> r;
      for (int64_t t = std::max<int64_t>(0, start); t < std::min(n, start + run); ++t) {
        proto.t = int32_t(t);
        r.push_back(proto);
      }
      if (!r.empty()) runs.push_back(std::move(r));
    }
  }
  for (size_t i = runs.size(); i > 1; --i) std::swap(runs[i - 1], runs[rng.below(i)]);  // Fisher–Yates
  std::vector<std::vector<WindowRef>> batches(1);
  for (const auto& r : runs)
    for (const WindowRef& w : r) {
      if (int64_t(batches.back().size()) == batch) batches.emplace_back();
      batches.back().push_back(w);
    }
  if (batches.back().empty()) batches.pop_back();
  return batches;
}

EpochBatches::EpochBatches(const TrajectorySet& set, const LoopConfig& loop) : set_(set), loop_(loop) {
  batches_ = epoch_batches(set_, loop_.batch, loop_.windows_per_run, loop_.seed, 0, loop_.hindsight_goals,
                           loop_.shift_cells);
}

const std::vector<WindowRef>& EpochBatches::get(int64_t epoch, int64_t i) {
  if (epoch != epoch_) {
    batches_ = epoch_batches(set_, loop_.batch, loop_.windows_per_run, loop_.seed, epoch,
                             loop_.hindsight_goals, loop_.shift_cells);
    epoch_ = epoch;
  }
  return batches_.at(size_t(i));
}

std::vector<std::vector<WindowRef>> ordered_batches(const TrajectorySet& set, int64_t batch) {
  std::vector<std::vector<WindowRef>> batches;
  for (const WindowRef& w : set.all_windows()) {
    if (batches.empty() || int64_t(batches.back().size()) == batch) batches.emplace_back();
    batches.back().push_back(w);
  }
  return batches;
}

}  // namespace wm::train
