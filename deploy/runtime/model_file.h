#pragma once
// The exported runtime model (`wmvs export` writes it, `wmvs-servo` reads it): one safetensors file holding
// the frozen world model (adapter, encoder, dynamics, error head) and policy weights under "world_model.*"
// and "policy.*", the channel map under "channel_map.*", and JSON metadata:
//   format "wmvs-model", version "1",
//   world_model / policy: every field of the model configs (nn/model_config_json.h),
//   sigma: [4] the per-component scale of the servo error the error head predicts in,
//   backbone: the identity string of the backbone the features came from,
//   perception: {"backbone": {...}, "tracker": {...}} as in the label config,
//   camera: {"width", "height", "fx", "fy", "cx", "cy"} the features were computed at,
//   runtime: {"predicted_error_gain": bool}, provenance: where the weights came from (informative),
//   checksum: "fnv1a64:<16 hex>" over every tensor (name, dtype, shape, bytes) and every other metadata
//   entry.
// PyTorch reads it with safetensors.torch.load_file (tests/torch_reference/read_model_file.py shows how).
#include <array>
#include <cstdint>
#include <map>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "core/fnv1a.h"
#include "deploy/types.h"
#include "nn/policy.h"
#include "nn/world_model.h"

namespace wm::deploy {

inline constexpr const char* kModelFormat = "wmvs-model";
inline constexpr int kModelFormatVersion = 1;

struct ModelInfo {
  nn::WorldModelConfig world_model;
  nn::PolicyConfig policy;
  std::array<double, 4> sigma{};
  std::string backbone;       // identity
  nlohmann::json perception;  // {"backbone": {...}, "tracker": {...}}
  Intrinsics camera;
  bool predicted_error_gain = true;
  nlohmann::json provenance;
};

// Metadata entries for `info` (everything but the checksum).
std::map<std::string, std::string> model_metadata(const ModelInfo& info);
// Parses and checks the metadata of a model file: format, version, configs. Throws std::runtime_error naming
// `path` and the offending entry.
ModelInfo parse_model_metadata(const std::map<std::string, std::string>& metadata, const std::string& path);

// The checksum (core/fnv1a.h) over a model file's content in a fixed order, so writer and reader agree.
class ModelChecksum {
 public:
  void tensor(const std::string& name, const std::string& dtype, const std::vector<int64_t>& shape,
              const void* data, uint64_t bytes);
  // Every metadata entry except "checksum", in key order.
  void metadata(const std::map<std::string, std::string>& metadata);
  std::string hex() const { return "fnv1a64:" + h_.hex(); }

 private:
  Fnv1a64 h_;
};

}  // namespace wm::deploy
