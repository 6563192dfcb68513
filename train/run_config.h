#pragma once
// The parts of a training config that both stages share: where the data is and what it must be, the model
// sizes, the optimizer, the learning-rate schedule and the loop (epochs, early stopping, checkpoints).
// Every key is read strictly (an unknown key is an error naming it); defaults are the paper's.
#include <array>
#include <cstdint>
#include <optional>
#include <string>

#include "core/config.h"
#include "nn/world_model.h"

namespace wm::train {

// How the action a_t = q̇_t of step t → t+1 is recovered from the logs.
enum class ActionSource {
  // (q_{t+1} − q_t) / Δt_{t+1}: exactly the displacement the runtime's interpolator executes for a
  // commanded velocity over one control period, so a_t·Δt_t is the joint motion that caused e_{t+1}.
  kFiniteDifference,
  kLoggedVelocity,  // q̇ as the robot reported it at frame t (an instantaneous sample)
};

struct DataConfig {
  std::string features;  // the feature file (`wmvs label` output); --features overrides it
  // What the feature file must have been labeled with: a backbone name ("oriented_gradients") matches the
  // identity the labeler recorded up to its parameters ("oriented_gradients_v1(cell=10,...)").
  std::string backbone;
  std::optional<std::array<double, 4>> sigma;  // when given, the file's σ must equal it (relative 1e-6)
  ActionSource action = ActionSource::kFiniteDifference;
};

struct OptimConfig {
  double lr = 3e-4, weight_decay = 0.01, beta1 = 0.9, beta2 = 0.999, eps = 1e-8;
  double clip_norm = 1.0;  // global gradient norm; 0 turns clipping off
  int64_t warmup_steps = 200;
  double min_lr = 1e-6;  // the cosine decays to this at the last step of max_epochs
};

struct LoopConfig {
  int64_t batch = 64;
  // Windows are drawn in runs of this many consecutive steps of one trajectory: the runs share frames, so
  // the adapter runs once per distinct frame (1 = independent windows, as the reference benchmark).
  int64_t windows_per_run = 8;
  // Share of training runs whose goal is a hindsight goal (a random frame of the same trajectory, labels
  // relative to it; see WindowRef). 0 = always the recorded goal image, as the paper trains.
  double hindsight_goals = 0;
  // Shift augmentation: each training run translates its frames and, independently, its goal image by up
  // to this many grid cells in x and y, with Δx, Δy relabeled exactly (see WindowRef). It makes the image,
  // not the joint state, the cue for where the target is. 0 = off, as the paper trains.
  int shift_cells = 0;
  int64_t max_epochs = 5000, patience = 200;  // patience: epochs without a better validation objective
  int64_t checkpoint_every_steps = 500;       // besides every epoch end
  int64_t max_steps = 0;                      // stop after this many optimizer steps (0 = no limit)
  int64_t validation_batch = 128;
  uint64_t seed = 0;  // initialization and data order
  int threads = 0;    // OpenMP threads (0 = the default)
};

// Reads a stage config file. A config may start from another one: {"base": "stage1.json", ...} (the path
// relative to this file) takes the base and applies the rest as a JSON merge patch (RFC 7386), so an
// ablation states only what it changes. Bases may chain; a cycle is an error.
nlohmann::json load_config_with_base(const std::string& path);

// Reads "data", "optim", "train" and the "model" object of a stage config.
DataConfig read_data_config(ConfigReader& data);
OptimConfig read_optim_config(ConfigReader& optim);
LoopConfig read_loop_config(ConfigReader& loop);
// Sizes of the world model; absent keys keep the paper's.
nn::WorldModelConfig read_world_model_config(ConfigReader& model);

const char* action_source_name(ActionSource a);

}  // namespace wm::train
