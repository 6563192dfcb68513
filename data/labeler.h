#pragma once
// Offline labeling (SPEC §5, paper §III-A/B): raw dataset → feature dataset. Per trajectory the goal
// image is segmented once, the initial image associated to it, every frame tracked causally; each frame
// gets its adapter input (32 channel-map components + the tracked mask), its servo coordinate e_t and
// validity m_t. The channel map is fitted before labeling and σ after it, both on the TRAINING split only.
//
// Ground truth: the only simulator ground truth this reads is the goal image's rendered target mask, and
// only when the segmenter is "roi" with roi_source "simulator" (a user's box drawn around it, then GrabCut)
// or "simulator_mask" (the mask itself; SPEC §5 allows the simulator to supply the goal region). No
// other ground truth (tag corners, poses, masks of other frames, goal joints) is ever opened here.
#include <atomic>
#include <functional>
#include <string>

#include "data/feature_dataset.h"
#include "deploy/perception/perception_config.h"

namespace wm::data {

struct LabelConfig {
  deploy::BackboneConfig backbone;
  deploy::TrackerOptions tracker;
  // Goal region: "roi" (a box refined by GrabCut) or "simulator_mask".
  std::string segmenter = "roi";
  std::string roi_source = "simulator";  // "simulator" (box around the rendered goal mask) or "file"
  std::string roi_file;                  // JSON {"<trajectory index>": [x, y, w, h], ...} when "file"
  int roi_margin = 8;                    // px the simulated user leaves around the target
  int grabcut_iterations = 3;
  // Channel map: fitted on frames of up to `trajectories` training trajectories (evenly spaced in the
  // sorted training list), `frames_per_trajectory` frames each (evenly spaced), every cell.
  int channel_map_trajectories = 40, channel_map_frames_per_trajectory = 3;
  bool has_intrinsics = false;  // "camera": {fx, fy, cx, cy}; else the raw file's collection config
  deploy::Intrinsics intrinsics;
  int threads = 0;  // trajectories labeled in parallel (0 = OpenMP's thread count)
  // Takes the tracker's quarter-turn locks out of the Δθ labels (unwrap_quarter_turns below). Off by
  // default: the corrected labels made the quick models converge less often in closed loop (BENCHMARKS,
  // Labeling); configs/label/unwrap_quarter_turns.json turns it on.
  bool unwrap_quarter_turns = false;
  std::string json;
};

// A four-fold symmetric target (a square board) lets the tracker lock on a quarter or half turn off, most
// often at the first association, until a later association corrects it; the Δθ labels then jump by about
// 90° there. The true rotation changes far less than 45° between two logged frames (5 Hz), so every jump
// larger than that between consecutive valid frames is removed in whole quarter turns, walking back from
// the last valid frame, whose association (the one nearest the goal) is trusted; results stay wrapped to
// (−π, π]. Invalid frames are left as they are. e (T,4): [Δx, Δy, Δlog s, Δθ].
void unwrap_quarter_turns(std::vector<std::array<double, 4>>& e, const std::vector<uint8_t>& valid);

// Reads configs/label/<name>.json strictly.
LabelConfig load_label_config(const std::string& path);

// The camera intrinsics labels are expressed in: the config's, else the simulator collection config's
// "rig.scene.camera" (defaults of the simulated camera where it gives none). Throws for imported data
// without intrinsics in the label config.
deploy::Intrinsics label_intrinsics(const LabelConfig& cfg, const RawDatasetReader& raw);

// Fits the channel map on training frames of `raw` described by `backbone` (the one cfg.backbone makes;
// deterministic; reads nothing outside the training split).
deploy::ChannelMap fit_training_channel_map(nn::Backbone& backbone, const LabelConfig& cfg,
                                            const RawDatasetReader& raw, int64_t* frames_used);

// σ: per-component root mean square of e over the valid frames of the training trajectories in `features`.
std::array<double, 4> fit_sigma(const FeatureDatasetReader& features, int64_t* frames_used);

struct LabelProgress {
  int64_t done = 0, total = 0, frames = 0;
};

// Labels every trajectory of `raw_path` into `out_path` (created; with `resume`, continued). Stops between
// trajectories when `stop` becomes true; returns true when the file is complete (σ written).
bool label_dataset(const LabelConfig& cfg, const std::string& raw_path, const std::string& out_path,
                   bool resume, const std::atomic<bool>& stop,
                   const std::function<void(const LabelProgress&)>& progress);

}  // namespace wm::data
