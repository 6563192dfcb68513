#pragma once
// Stage 1 (SPEC §6, paper §III-C): train the world model from a config on the feature file's training
// split, early-stopping on its validation split.
#include <atomic>
#include <string>

#include <nlohmann/json.hpp>

#include "data/feature_dataset.h"
#include "nn/world_model.h"
#include "train/run_config.h"
#include "train/stage1_loss.h"
#include "train/trainer.h"
#include "train/windows.h"

namespace wm::train {

struct Stage1Config {
  std::string path;  // the config file
  std::string out;   // run directory ("out"; --out overrides)
  DataConfig data;
  nn::WorldModelConfig model;
  Stage1LossConfig loss;
  OptimConfig optim;
  LoopConfig loop;
  // The config as written minus the paths (data.features, out), which may be overridden: what a
  // checkpoint stores and a resume must match.
  nlohmann::json identity;
};

// Reads configs/{paper,quick}/stage1*.json strictly ("stage": 1).
Stage1Config load_stage1_config(const std::string& path);
Stage1Config parse_stage1_config(ConfigReader& root, const nlohmann::json& raw);

// What a model trained on a feature file depends on: the backbone identity, σ and the channel map
// (checksum). Stored in checkpoints; a dataset that differs is refused.
nlohmann::json dataset_fingerprint(const data::FeatureInfo& info);
// Refuses a feature file that does not fit the config (backbone, pinned σ, input channels), naming why.
void check_dataset(const DataConfig& data, const nn::WorldModelConfig& model, const data::FeatureInfo& info,
                   const std::string& features_path);

struct StageRunOptions {
  std::string features;  // overrides data.features when not empty
  std::string out;       // overrides out when not empty
  bool resume = false;
  const std::atomic<bool>* stop = nullptr;
  bool show_progress = true;
};

// Trains (or resumes) and writes curves.png into the run directory.
TrainResult train_stage1(const Stage1Config& cfg, const StageRunOptions& run);

// Loads <run>/best.safetensors (refusing weights of another stage, config or dataset), evaluates it on
// `split` ("train", "val" or "test") and writes eval_<split>.md / .json into the run directory. Returns the
// JSON report; `markdown` receives the Markdown one.
nlohmann::json evaluate_stage1_run(const Stage1Config& cfg, const StageRunOptions& run,
                                   const std::string& split, std::string* markdown);
// Loads best weights into a model built from the config, checking the file's metadata against it.
void load_stage1_weights(nn::WorldModel& model, const std::string& path, const Stage1Config& cfg,
                         const nlohmann::json& fingerprint);

// The trajectories of `split` ("train", "val" or "test"); refuses another name or an empty split.
const std::vector<int64_t>& split_indices(const data::FeatureInfo& info, const std::string& split,
                                          const std::string& features_path);
// Writes eval_<split>.json / .md atomically into the run directory and redraws its curves.png.
void write_eval_report(const std::string& dir, const std::string& split, const nlohmann::json& report,
                       const std::string& markdown, const std::string& plot_title);

// The paths a run uses after overrides.
std::string features_path(const DataConfig& data, const StageRunOptions& run, const std::string& config_path);
std::string run_dir(const std::string& out, const StageRunOptions& run, const std::string& config_path);

}  // namespace wm::train
