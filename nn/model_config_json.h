#pragma once
// Every field of the model configurations as JSON, for the files that must rebuild a model exactly:
// checkpoints and the exported runtime model. Unlike the user-facing configs (train/run_config.h), every key
// is written and every key is required on reading.
#include <string>

#include <nlohmann/json.hpp>

#include "nn/policy.h"
#include "nn/world_model.h"

namespace wm::nn {

nlohmann::json world_model_config_json(const WorldModelConfig& cfg);
// Throws std::runtime_error "<where>: malformed world model config: …" for a missing or mistyped key.
WorldModelConfig world_model_config_from_json(const nlohmann::json& j, const std::string& where);

nlohmann::json policy_config_json(const PolicyConfig& cfg);
PolicyConfig policy_config_from_json(const nlohmann::json& j, const std::string& where);

}  // namespace wm::nn
