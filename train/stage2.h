#pragma once
// Stage 2 (SPEC §6, paper §III-D): train the policy from a config on the feature file's training split with
// the Stage 1 world model frozen, early-stopping on the validation split.
//
// The world model comes from a Stage 1 run: "world_model": {"config": "<stage 1 config>", "weights": F}
// (the config path relative to the Stage 2 config's directory; weights default to the Stage 1 config's
// <out>/best.safetensors, --world-model overrides). Its weights are refused unless they are Stage 1 weights
// of that config's model sizes, trained on data with this feature file's fingerprint. Their identity (a
// hash of the file) joins the dataset fingerprint in every Stage 2 checkpoint, so a resume or an evaluation
// against another world model is refused.
#include <atomic>
#include <string>

#include <nlohmann/json.hpp>

#include "nn/policy.h"
#include "nn/world_model.h"
#include "train/run_config.h"
#include "train/stage1.h"
#include "train/stage2_loss.h"
#include "train/trainer.h"

namespace wm::train {

struct Stage2Config {
  std::string path;  // the config file
  std::string out;   // run directory ("out"; --out overrides)
  DataConfig data;
  Stage1Config world_model;  // the Stage 1 config the frozen world model is built from
  std::string
      world_model_path;  // its weights ("world_model.weights", default <stage 1 out>/best.safetensors)
  nn::PolicyConfig policy;
  Stage2LossConfig loss;
  // Runtime hint stored with the weights: whether the controller attenuates commands near the goal by the
  // predicted error d(ê) (paper §III-E). false for the "w/o error guidance" ablation; the runtime reads it.
  bool predicted_error_gain = true;
  OptimConfig optim;
  LoopConfig loop;
  // The config as written minus the paths (out, data.features, world_model) and free text: what a
  // checkpoint stores and a resume must match. The world model's identity is in the fingerprint.
  nlohmann::json identity;
};

// Reads configs/{paper,quick}/stage2*.json strictly ("stage": 2), and the Stage 1 config it names.
Stage2Config load_stage2_config(const std::string& path);
// The "policy" object of a Stage 2 config; absent keys keep the paper's sizes.
nn::PolicyConfig read_policy_config(ConfigReader& policy);

struct Stage2RunOptions : StageRunOptions {
  std::string world_model;  // overrides world_model.weights when not empty
};

// The frozen world model: built from the Stage 1 config, weights checked (stage, model sizes, dataset
// fingerprint `data`) and loaded, parameters frozen, eval mode. `identity` receives the weights' hash.
std::unique_ptr<nn::WorldModel> load_frozen_world_model(const Stage2Config& cfg, const std::string& weights,
                                                        const nlohmann::json& data_fingerprint,
                                                        std::string* identity);
// Refuses a policy config that does not fit the world model, naming the key.
void check_policy_fits_world_model(const Stage2Config& cfg);
// FNV-1a 64 of a file's bytes, as 16 hex digits.
std::string file_hash(const std::string& path);

// Trains (or resumes) and writes curves.png into the run directory.
TrainResult train_stage2(const Stage2Config& cfg, const Stage2RunOptions& run);

// Loads <run>/best.safetensors (refusing weights of another stage, policy size, dataset or world model),
// evaluates it on `split` and writes eval_<split>.md / .json and curves.png into the run directory.
nlohmann::json evaluate_stage2_run(const Stage2Config& cfg, const Stage2RunOptions& run,
                                   const std::string& split, std::string* markdown);

// The weights path the run uses after overrides.
std::string world_model_weights(const Stage2Config& cfg, const Stage2RunOptions& run);

}  // namespace wm::train
