#pragma once
// The training loop both stages share: AdamW over the task's parameters, warm-up + cosine learning rate,
// global-norm clipping, validation at every epoch end with early stopping, atomic checkpoints (every
// `checkpoint_every_steps` and at every epoch end) from which a run resumes exactly, metrics as JSON
// lines and a progress line.
//
// Files in the run directory:
//   checkpoint.safetensors  "model.<name>" weights, "optim.<name>" AdamW state; metadata: format, the stage
//                           config, the dataset fingerprint and the loop position (JSON)
//   best.safetensors        the weights with the best validation objective so far (plain names), same
//   metadata metrics.jsonl           {"kind":"step",…} per optimizer step, {"kind":"epoch",…} per epoch
//
// Exact resume: the data order is a function of (seed, epoch), the schedule of the step index, and the
// checkpoint holds weights, optimizer state, early-stopping state and the running epoch sums, so a run
// interrupted anywhere and resumed ends with the weights of an uninterrupted one. Metrics written after
// the checkpoint are dropped on resume.
#include <atomic>
#include <cstdint>
#include <map>
#include <string>
#include <utility>
#include <vector>

#include <nlohmann/json.hpp>

#include "core/optim.h"
#include "nn/module.h"
#include "train/run_config.h"

namespace wm::train {

using Scalars = std::vector<std::pair<std::string, double>>;

class TrainingTask {
 public:
  virtual ~TrainingTask() = default;
  // The module whose parameters are trained and saved.
  virtual nn::Module& trained_module() = 0;
  virtual int64_t batches_per_epoch() const = 0;
  // The loss of batch `i` of `epoch` with its graph; named terms go to the metrics.
  virtual Tensor loss(int64_t epoch, int64_t i, Scalars& terms) = 0;
  // Validation: returns the early-stopping objective (lower is better) and fills named scalars.
  virtual double validate(Scalars& scalars) = 0;
};

struct TrainerOptions {
  OptimConfig optim;
  LoopConfig loop;
  std::string run_dir;
  bool resume = false;
  std::string stage;           // "stage1" / "stage2": a checkpoint of another stage is refused
  nlohmann::json config;       // the stage config as read: stored, and compared on resume
  nlohmann::json fingerprint;  // what the data must be (backbone, σ, channel map): compared on resume
  const std::atomic<bool>* stop = nullptr;  // Ctrl-C: checkpoint and return
  bool show_progress = true;
};

struct TrainResult {
  int64_t steps = 0, epochs = 0, best_epoch = -1;
  double best_objective = 0;
  bool early_stopped = false, interrupted = false, already_done = false;
  std::string stop_reason;
};

TrainResult run_training(TrainingTask& task, const TrainerOptions& options);

// Checkpoint metadata keys.
inline constexpr const char* kCheckpointFormat = "wmvs-checkpoint";
inline constexpr int kCheckpointVersion = 1;

struct CheckpointMeta {
  std::string stage;
  nlohmann::json config, fingerprint, position;
};
// Reads and checks the metadata of a checkpoint or best-weights file (format, version); errors name the file.
CheckpointMeta read_checkpoint_meta(const std::map<std::string, std::string>& metadata,
                                    const std::string& path);
std::map<std::string, std::string> checkpoint_metadata(const std::string& stage, const nlohmann::json& config,
                                                       const nlohmann::json& fingerprint,
                                                       const nlohmann::json& position);
// Compares a stored fingerprint with the data's; throws naming every field that differs.
void check_fingerprint(const nlohmann::json& stored, const nlohmann::json& actual, const std::string& what);

}  // namespace wm::train
