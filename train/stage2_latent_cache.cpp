#include "train/stage2_latent_cache.h"

#include <cstring>
#include <stdexcept>
#include <string>

#include "core/autograd.h"
#include "core/ops/shape_ops.h"

namespace wm::train {

Stage2LatentCache::Stage2LatentCache(const nn::WorldModel& wm, const TrajectorySet& set, int64_t batch) {
  if (batch < 1) throw std::invalid_argument("Stage2LatentCache: batch must be positive");
  NoGradGuard no_grad;
  const int64_t n_traj = int64_t(set.trajectories.size());
  first_row_.resize(size_t(n_traj));
  window_count_.resize(size_t(n_traj));
  int64_t total = 0;
  for (int64_t i = 0; i < n_traj; ++i) {
    first_row_[size_t(i)] = total;
    window_count_[size_t(i)] = std::max<int64_t>(0, set.trajectories[size_t(i)].frames - 1);
    total += window_count_[size_t(i)];
  }
  if (total == 0) return;
  std::vector<bool> goal_done(size_t(n_traj), false);
  int64_t row = 0;
  for (const std::vector<WindowRef>& windows : ordered_batches(set, batch)) {
    const Stage2Latents z = stage2_latents(wm, make_batch(set, windows, wm.cfg.history));
    const Tensor z_t = z.z_t.contiguous(), z_g = z.z_g.contiguous();
    const int64_t D = z_t.size(1), B = z_t.size(0), row_bytes = D * int64_t(dtype_size(z_t.dtype()));
    if (!z_t_.defined()) {
      z_t_ = Tensor::empty({total, D}, z_t.dtype());
      z_g_ = Tensor::empty({n_traj, D}, z_t.dtype());
    }
    // ordered_batches lists the windows in trajectory then time order: row r of the cache is window r.
    std::memcpy(static_cast<char*>(z_t_.raw_data()) + row * row_bytes, z_t.raw_data(), size_t(B * row_bytes));
    for (int64_t s = 0; s < B; ++s) {
      const int32_t traj = windows[size_t(s)].traj;
      if (goal_done[size_t(traj)]) continue;
      std::memcpy(static_cast<char*>(z_g_.raw_data()) + traj * row_bytes,
                  static_cast<const char*>(z_g.raw_data()) + s * row_bytes, size_t(row_bytes));
      goal_done[size_t(traj)] = true;
    }
    row += B;
  }
  if (row != total) throw std::logic_error("Stage2LatentCache: the ordered windows do not fill the cache");
}

bool Stage2LatentCache::covers(const std::vector<WindowRef>& windows) const {
  for (const WindowRef& w : windows) {
    if (w.goal != -1 || w.shift_x || w.shift_y || w.goal_shift_x || w.goal_shift_y) return false;
    if (w.traj < 0 || size_t(w.traj) >= first_row_.size() || w.t < 0 || w.t >= window_count_[size_t(w.traj)])
      return false;
  }
  return !windows.empty();
}

Stage2Latents Stage2LatentCache::gather(const std::vector<WindowRef>& windows) const {
  if (!covers(windows))
    throw std::invalid_argument(
        "Stage2LatentCache::gather: a window has a hindsight goal, a shift or lies outside the cached set");
  std::vector<int64_t> rows, goals;
  rows.reserve(windows.size()), goals.reserve(windows.size());
  for (const WindowRef& w : windows) {
    rows.push_back(first_row_[size_t(w.traj)] + w.t);
    goals.push_back(w.traj);
  }
  NoGradGuard no_grad;
  return {index_select(z_t_, 0, Index(std::move(rows))), index_select(z_g_, 0, Index(std::move(goals)))};
}

int64_t Stage2LatentCache::bytes() const {
  return z_t_.defined() ? int64_t(z_t_.numel() + z_g_.numel()) * int64_t(dtype_size(z_t_.dtype())) : 0;
}

}  // namespace wm::train
