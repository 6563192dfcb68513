#include "deploy/runtime/model_file.h"

#include <cstdio>
#include <stdexcept>

#include "nn/model_config_json.h"

namespace wm::deploy {

std::map<std::string, std::string> model_metadata(const ModelInfo& info) {
  const Intrinsics& c = info.camera;
  return {
      {"format", kModelFormat},
      {"version", std::to_string(kModelFormatVersion)},
      {"world_model", nn::world_model_config_json(info.world_model).dump()},
      {"policy", nn::policy_config_json(info.policy).dump()},
      {"sigma", nlohmann::json(info.sigma).dump()},
      {"backbone", info.backbone},
      {"perception", info.perception.dump()},
      {"camera",
       nlohmann::json{
           {"width", c.width}, {"height", c.height}, {"fx", c.fx}, {"fy", c.fy}, {"cx", c.cx}, {"cy", c.cy}}
           .dump()},
      {"runtime", nlohmann::json{{"predicted_error_gain", info.predicted_error_gain}}.dump()},
      {"provenance", info.provenance.dump()},
  };
}

ModelInfo parse_model_metadata(const std::map<std::string, std::string>& md, const std::string& path) {
  auto entry = [&](const std::string& key) -> const std::string& {
    auto it = md.find(key);
    if (it == md.end())
      throw std::runtime_error(path + ": not a WM-VS model file (no '" + key + "' metadata)");
    return it->second;
  };
  if (entry("format") != kModelFormat)
    throw std::runtime_error(path + ": format '" + entry("format") + "', expected '" + kModelFormat +
                             "' (a training checkpoint? run `wmvs export` first)");
  if (entry("version") != std::to_string(kModelFormatVersion))
    throw std::runtime_error(path + ": model format version " + entry("version") +
                             ", this runtime reads version " + std::to_string(kModelFormatVersion) +
                             " (export it again with this version)");
  auto json = [&](const std::string& key) {
    try {
      return nlohmann::json::parse(entry(key));
    } catch (const nlohmann::json::exception& e) {
      throw std::runtime_error(path + ": metadata '" + key + "' is not valid JSON: " + e.what());
    }
  };
  ModelInfo info;
  info.world_model = nn::world_model_config_from_json(json("world_model"), path);
  info.policy = nn::policy_config_from_json(json("policy"), path);
  try {
    info.sigma = json("sigma").get<std::array<double, 4>>();
    const nlohmann::json cam = json("camera");
    info.camera.width = cam.at("width"), info.camera.height = cam.at("height");
    info.camera.fx = cam.at("fx"), info.camera.fy = cam.at("fy");
    info.camera.cx = cam.at("cx"), info.camera.cy = cam.at("cy");
    info.predicted_error_gain = json("runtime").at("predicted_error_gain");
  } catch (const nlohmann::json::exception& e) {
    throw std::runtime_error(path + ": malformed metadata (sigma, camera or runtime): " + e.what());
  }
  for (double s : info.sigma)
    if (!(s > 0)) throw std::runtime_error(path + ": sigma entries must be positive");
  info.backbone = entry("backbone");
  info.perception = json("perception");
  if (!info.perception.is_object() || !info.perception.contains("backbone"))
    throw std::runtime_error(path + ": metadata 'perception' has no 'backbone' object");
  info.provenance = md.count("provenance") ? json("provenance") : nlohmann::json::object();
  if (info.policy.latent != info.world_model.latent || info.policy.history != info.world_model.history)
    throw std::runtime_error(path + ": the policy (latent " + std::to_string(info.policy.latent) +
                             ", history " + std::to_string(info.policy.history) +
                             ") does not fit the world model (latent " +
                             std::to_string(info.world_model.latent) + ", history " +
                             std::to_string(info.world_model.history) + ")");
  return info;
}

void ModelChecksum::tensor(const std::string& name, const std::string& dtype,
                           const std::vector<int64_t>& shape, const void* data, uint64_t n) {
  h_.add(name.data(), name.size() + 1);  // with the terminating zero: names cannot run into each other
  h_.add(dtype.data(), dtype.size() + 1);
  for (int64_t d : shape) h_.add(&d, sizeof d);
  h_.add(data, n);
}

void ModelChecksum::metadata(const std::map<std::string, std::string>& md) {
  for (const auto& [k, v] : md) {
    if (k == "checksum") continue;
    h_.add(k.data(), k.size() + 1);
    h_.add(v.data(), v.size() + 1);
  }
}

}  // namespace wm::deploy
