#pragma once
// `wmvs export`: the Stage 1 world model, the Stage 2 policy and the perception settings of the feature file
// they were trained on, frozen into the one file the runtime reads (deploy/runtime/model_file.h).
#include <string>

#include "deploy/perception/channel_map.h"
#include "deploy/runtime/model_file.h"
#include "nn/policy.h"
#include "nn/world_model.h"

namespace wm::train {

struct ExportRequest {
  std::string stage1;    // Stage 1 weights (<run>/best.safetensors)
  std::string stage2;    // Stage 2 weights trained against exactly those
  std::string features;  // the feature file both were trained on: channel map, backbone, tracker, camera
  std::string out;       // model file, written atomically
};

// Checks that the three inputs belong together (stage names, the policy's world-model hash, the dataset
// fingerprint: backbone, channel map, σ) and writes the model file. Throws naming the file and the mismatch;
// `out` is untouched on any error. Returns the model file's checksum.
std::string export_model(const ExportRequest& request);

// Writes a model file from in-memory modules (what export_model does after its checks; tests use it too).
// info.world_model and info.policy must describe wm and policy.
std::string write_model_file(const std::string& out, const nn::WorldModel& wm, const nn::Policy& policy,
                             const deploy::ChannelMap& map, const deploy::ModelInfo& info);

}  // namespace wm::train
