#pragma once
// The frozen world model's latents of every window of a trajectory set, computed once before Stage 2
// trains. The world model never changes in Stage 2, a window's z_t is a function of its logged frames,
// joint states, previous actions and Δt alone, and z_g of the recorded goal image alone, so recomputing them
// every step (the adapter on each distinct frame and the causal encoder, at paper sizes a quarter of the
// step) would repeat the same arithmetic every epoch. The gradient never reaches them either way: the
// policy's loss depends on z_t and z_g only as constants (stage2_loss.h).
//
// Only windows read exactly as logged are cached: the recorded goal (goal = −1) and no shift. A batch with
// a hindsight goal or a shifted window is not covered and is computed from its images as before.
#include <cstdint>
#include <vector>

#include "nn/world_model.h"
#include "train/stage2_loss.h"
#include "train/windows.h"

namespace wm::train {

class Stage2LatentCache {
 public:
  // Runs the frozen world model over every window of `set` (ordered_batches of `batch` windows).
  Stage2LatentCache(const nn::WorldModel& wm, const TrajectorySet& set, int64_t batch);

  // Whether every window is one the cache holds (recorded goal, no shift, a window of the set).
  bool covers(const std::vector<WindowRef>& windows) const;
  // The latents of the windows, in their order: (B, D) each, no graph. Throws unless covers(windows).
  Stage2Latents gather(const std::vector<WindowRef>& windows) const;

  int64_t windows() const { return z_t_.defined() ? z_t_.size(0) : 0; }
  int64_t bytes() const;

 private:
  std::vector<int64_t> first_row_;  // per trajectory: the row of its window t = 0 in z_t_
  std::vector<int64_t> window_count_;
  Tensor z_t_;  // (windows, D): every window t = 0 … T−2 of every trajectory, in trajectory then time order
  Tensor z_g_;  // (trajectories, D): each trajectory's recorded goal image
};

}  // namespace wm::train
