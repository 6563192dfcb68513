#include "nn/model_config_json.h"

#include <stdexcept>

namespace wm::nn {

nlohmann::json world_model_config_json(const WorldModelConfig& c) {
  return {{"latent", c.latent},
          {"layers", c.layers},
          {"heads", c.heads},
          {"ff", c.ff},
          {"history", c.history},
          {"adapter_widths", c.adapter_widths},
          {"pool", c.pool},
          {"groups", c.groups},
          {"anchor_seed", c.anchor_seed},
          {"dynamics_hidden", c.dynamics_hidden},
          {"error_hidden", c.error_hidden},
          {"error_dim", c.error_dim},
          {"q_dim", c.q_dim},
          {"action_dim", c.action_dim},
          {"in_channels", c.in_channels},
          {"image_size", c.image_size},
          {"normalize_proprio", c.normalize_proprio},
          {"mask_moments", c.mask_moments}};
}

WorldModelConfig world_model_config_from_json(const nlohmann::json& j, const std::string& where) {
  WorldModelConfig c;
  try {
    c.latent = j.at("latent"), c.layers = j.at("layers"), c.heads = j.at("heads"), c.ff = j.at("ff");
    c.history = j.at("history");
    c.adapter_widths = j.at("adapter_widths").get<std::vector<int64_t>>();
    c.pool = j.at("pool"), c.groups = j.at("groups"), c.anchor_seed = j.at("anchor_seed");
    c.dynamics_hidden = j.at("dynamics_hidden"), c.error_hidden = j.at("error_hidden");
    c.error_dim = j.at("error_dim"), c.q_dim = j.at("q_dim"), c.action_dim = j.at("action_dim");
    c.in_channels = j.at("in_channels"), c.image_size = j.at("image_size");
    c.normalize_proprio = j.at("normalize_proprio");
    c.mask_moments = j.value("mask_moments", false);  // absent in files written before the option
  } catch (const nlohmann::json::exception& e) {
    throw std::runtime_error(where + ": malformed world model config: " + e.what());
  }
  return c;
}

nlohmann::json policy_config_json(const PolicyConfig& c) {
  return {{"latent", c.latent},         {"layers", c.layers},
          {"heads", c.heads},           {"ff", c.ff},
          {"history", c.history},       {"q_dim", c.q_dim},
          {"action_dim", c.action_dim}, {"normalize_proprio", c.normalize_proprio}};
}

PolicyConfig policy_config_from_json(const nlohmann::json& j, const std::string& where) {
  PolicyConfig c;
  try {
    c.latent = j.at("latent"), c.layers = j.at("layers"), c.heads = j.at("heads"), c.ff = j.at("ff");
    c.history = j.at("history"), c.q_dim = j.at("q_dim"), c.action_dim = j.at("action_dim");
    c.normalize_proprio = j.at("normalize_proprio");
  } catch (const nlohmann::json::exception& e) {
    throw std::runtime_error(where + ": malformed policy config: " + e.what());
  }
  return c;
}

}  // namespace wm::nn
