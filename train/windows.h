#pragma once
// Training windows over a feature file (SPEC §6). A sample at step t of a trajectory holds the h+2 frames
// t−h … t+1: the encoder sees t−h … t (the current latent z_t) and t−h+1 … t+1 (the next-latent target);
// the step t → t+1 supplies the action a_t, Δt_t and the labels e_t, m_t, e_{t+1}, m_{t+1}. Steps before
// the first frame repeat frame 0 (with no previous action), as the runtime fills its ring buffer at start.
//
// What may enter a batch is decided in one place, ModelData::from_features: the adapter inputs of the
// frames and of the goal image, the joint states, timing and the labels. The label file's diagnostics
// (mask warps, match counts, the goal mask and centroid) are not copied, and the feature file holds no
// goal joint state or other simulator ground truth at all (data/README.md).
#include <array>
#include <cstdint>
#include <vector>

#include "core/ops/shape_ops.h"
#include "core/tensor.h"
#include "data/feature_dataset.h"
#include "train/run_config.h"

namespace wm::train {

// One trajectory as the models see it.
struct ModelData {
  int64_t index = 0;                 // trajectory index in the feature file
  int64_t frames = 0;                // T
  std::vector<uint16_t> goal_input;  // (C,S,S) float16 bits
  std::vector<uint16_t> inputs;      // (T,C,S,S) float16 bits
  std::vector<float> q;              // (T,7) rad
  std::vector<float> a_prev;         // (T,7): the action that led into frame k (a_{k−1}); zeros at k = 0
  std::vector<float> dt;             // (T,) s: Δt into frame k
  std::vector<float> e;              // (T,4) e/σ (σ units); zeros where invalid
  std::vector<uint8_t> valid;        // (T,) m_t

  static ModelData from_features(const data::FeatureTrajectory& f, int64_t index, ActionSource action,
                                 const std::array<double, 4>& sigma);
};

struct WindowRef {
  int32_t traj = 0;  // position in the TrajectorySet
  int32_t t = 0;     // current step, 0 <= t <= T−2
  // The goal: −1 = the trajectory's goal image I_g. A frame index j ≥ 0 is a hindsight goal: frame j of the
  // same trajectory stands in for the goal image, and since the servo coordinate is a difference of the
  // target's image pose with the goal's, the labels become e_t − e_j (rotation re-wrapped), valid where both
  // are.
  int32_t goal = -1;
  // Shift augmentation (training only): the window's frames are translated by (shift_x, shift_y) whole grid
  // cells and the goal image by (goal_shift_x, goal_shift_y), zero-filled where content enters. A grid
  // translation of the content is a translation of the target in the image, so the labels' Δx, Δy move by
  // exactly (shift − goal_shift) · cell / f; scale and rotation are unchanged.
  int8_t shift_x = 0, shift_y = 0, goal_shift_x = 0, goal_shift_y = 0;
};

class TrajectorySet {
 public:
  // Loads the listed trajectories (e.g. one split) from the feature file.
  static TrajectorySet load(const data::FeatureDatasetReader& reader, const std::vector<int64_t>& indices,
                            ActionSource action);
  std::vector<ModelData> trajectories;
  std::array<double, 4> sigma{};
  int64_t channels = 0, size = 0;  // adapter input C and S
  // What a one-cell shift adds to Δx, Δy in σ units: (frame size / 32) / f / σ. Zero when the feature file
  // does not record its frame size (then shift augmentation is refused).
  std::array<double, 2> cell_label{};
  int64_t frame_count() const;
  // Every window t = 0 … T−2 of every trajectory, in trajectory then time order.
  std::vector<WindowRef> all_windows() const;
};

// A batch of B windows of L = h+1 tokens (plus the next frame). The adapter runs once per distinct frame:
// token (b, j) reads row token_rows[b·(L+1) + j] of `images`, the goal of sample b row goal_rows[b].
struct WindowBatch {
  int64_t B = 0, L = 0;
  Tensor images;          // (U, C, S, S) the distinct frames, then the distinct goal images
  Index token_rows;       // (B·(L+1),) frames t−h … t+1 of each sample
  Index goal_rows;        // (B,)
  Tensor q, a_prev, dt;   // (B, L+1, 7), (B, L+1, 7), (B, L+1, 1) for frames t−h … t+1
  Tensor q_t, a_t, dt_t;  // (B, 7), (B, 7), (B, 1): the step t → t+1
  Tensor e_t, e_tp1;      // (B, 4) σ units
  Tensor m_t, m_tp1;      // (B, 1) validity
  std::vector<WindowRef> windows;
};

// with_images = false leaves `images` undefined (the rows are still numbered): for a caller whose latents
// come from elsewhere (Stage2LatentCache), so no frame is widened for nothing.
WindowBatch make_batch(const TrajectorySet& set, const std::vector<WindowRef>& windows, int history,
                       bool with_images = true);

// The training order of one epoch: windows grouped in runs of `run` consecutive steps of one trajectory
// (random phase per trajectory), the runs shuffled, then cut into batches of `batch`. A pure function of
// (seed, epoch), so a resumed run replays the same order without storing it.
// With hindsight_probability > 0, each run's goal is, with that probability, a random valid frame of
// its trajectory instead of I_g (training only; evaluation always uses I_g). With shift_cells > 0 each run
// draws a frame shift and a goal shift, each component uniform in [−shift_cells, shift_cells].
std::vector<std::vector<WindowRef>> epoch_batches(const TrajectorySet& set, int64_t batch, int64_t run,
                                                  uint64_t seed, int64_t epoch,
                                                  double hindsight_probability = 0, int shift_cells = 0);
// The training batches of the current epoch, drawn by epoch_batches from the loop config and redrawn
// when a new epoch is asked for: what a training task indexes by (epoch, batch).
class EpochBatches {
 public:
  EpochBatches(const TrajectorySet& set, const LoopConfig& loop);
  const std::vector<WindowRef>& get(int64_t epoch, int64_t i);
  int64_t size() const { return int64_t(batches_.size()); }

 private:
  const TrajectorySet& set_;
  LoopConfig loop_;
  int64_t epoch_ = 0;
  std::vector<std::vector<WindowRef>> batches_;
};

// Every window once, in order, cut into batches (validation and evaluation).
std::vector<std::vector<WindowRef>> ordered_batches(const TrajectorySet& set, int64_t batch);

}  // namespace wm::train
