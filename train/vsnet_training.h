#pragma once
// Training the VSNet-E2H baseline (paper §IV-B, SPEC §9) with the project's engine on the TRAINING split of
// a raw dataset: `wmvs train-vsnet --config configs/baselines/vsnet.json --raw RAW.h5 --out DIR`.
//
// Samples are pairs (frame i, frame j) of one trajectory: the network sees frame i as the current and frame
// j as the desired image and regresses T_rel = tool(q_i)⁻¹ · tool(q_j), the pose of the TCP at frame j in
// the TCP frame at frame i, from the logged joint states through the RM75 forward kinematics with the tool
// offset the dataset was collected with. The trajectory's goal image is not used: its joint state is logged
// only in the evaluation-only ground-truth group (goal_q), which never reaches a training loss.
//
// A training batch takes `trajectories_per_batch` trajectories and `frames_per_trajectory` frames of each
// (seeded, without replacement), runs the trunk once per frame and pairs every frame with every frame of its
// trajectory (i = j included: the identity), so a batch of N images gives Σ k² pairs.
//
// The loop (AdamW, warm-up + cosine schedule, clipping, validation every epoch on the validation split with
// early stopping, resumable checkpoints, metrics.jsonl) is train/trainer.h's. When it ends, the best
// validation weights are written to DIR/vsnet.safetensors (train/vsnet_estimator.h's format) and evaluated
// on the test split: DIR/report.json and DIR/report.md (frame pairs labelled from the logged joints; where
// the dataset has ground truth, also every frame against the recorded goal image, labelled with the
// evaluation-only goal_q: a measurement, never a loss).
#include <atomic>
#include <optional>
#include <string>

#include <nlohmann/json.hpp>

#include "data/raw_dataset.h"
#include "deploy/rm75_kinematics.h"
#include "nn/vsnet.h"
#include "train/run_config.h"
#include "train/tag_errors.h"  // pose_error: the evaluation's translation (mm) and geodesic rotation (deg)
#include "train/trainer.h"

namespace wm::train {

struct VsNetLossConfig {
  bool mse = false;   // translation: MSE instead of smooth-L1
  double beta = 0.1;  // smooth-L1 transition, in translation units
  double lambda_t = 1.0;
  double lambda_q = 10.0;  // weight of the quaternion distance 1 − |⟨q̂, q⟩|
};

struct VsNetPairsConfig {
  int64_t trajectories_per_batch = 4;
  int64_t frames_per_trajectory = 8;
  // Validation and the test report pair every two of this many evenly spaced frames of each trajectory.
  int64_t eval_frames = 8;
};

struct VsNetTrainConfig {
  std::string path;  // the config file
  std::string out;   // run directory (--out overrides)
  std::string raw;   // the raw dataset (--raw overrides)
  // The tool offset along the flange z axis (m). A simulated dataset records the one it was collected
  // with (rig.robot.mount_offset of its collection config), which is used and must agree when given here;
  // an imported real-robot dataset records none, so its config must give it.
  std::optional<double> mount_offset;
  nn::VsNetConfig model;
  VsNetLossConfig loss;
  VsNetPairsConfig pairs;
  OptimConfig optim;
  LoopConfig loop;  // max_epochs, patience, checkpoint_every_steps, max_steps, seed, threads
  // The config minus out, description and data.raw: stored in checkpoints and the weights file.
  nlohmann::json identity;
};

// Reads configs/baselines/vsnet*.json strictly ("baseline": "vsnet"; "base" chains allowed); errors name the
// file and the dotted key.
VsNetTrainConfig load_vsnet_config(const std::string& path);

struct VsNetRunOptions {
  std::string raw;  // overrides the config's data.raw when not empty
  std::string out;  // overrides the config's out when not empty
  bool resume = false;
  const std::atomic<bool>* stop = nullptr;
  bool show_progress = true;
};

struct VsNetRunResult {
  TrainResult train;
  std::string run_dir, weights;  // weights: <run_dir>/vsnet.safetensors (empty when interrupted)
  nlohmann::json report;         // the test-split report (empty when interrupted)
  double seconds = 0;            // data loading + training + evaluation, this invocation
};

VsNetRunResult train_vsnet(const VsNetTrainConfig& cfg, const VsNetRunOptions& run);

// The training label: the TCP pose at q_goal in the TCP frame at q_current, tool(q_current)⁻¹ · tool(q_goal).
deploy::Pose vsnet_label(const deploy::RM75Kinematics& kin, const data::Joints& q_current,
                         const data::Joints& q_goal);

// The flange-to-tool transform the dataset's labels use: from the collection config of a simulated dataset
// (what deploy::SimRig mounts), else `configured`; a configured value that disagrees with the dataset's is
// an error naming both.
deploy::Pose dataset_flange_T_tool(const data::DatasetInfo& info, std::optional<double> configured,
                                   const std::string& raw_path, const std::string& config_path);

}  // namespace wm::train
