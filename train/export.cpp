#include "train/export.h"

#include <filesystem>
#include <stdexcept>

#include "core/safetensors.h"
#include "data/feature_dataset.h"
#include "train/run_config.h"
#include "train/stage1.h"
#include "train/stage2.h"
#include "train/trainer.h"

namespace wm::train {

namespace fs = std::filesystem;

namespace {

CheckpointMeta checkpoint(const std::string& path, const std::string& stage, SafetensorsFile* file) {
  if (!fs::exists(path)) throw std::runtime_error(path + ": no such file");
  *file = load_safetensors(path);
  CheckpointMeta meta = read_checkpoint_meta(file->metadata, path);
  if (meta.stage != stage)
    throw std::runtime_error(path + ": " + meta.stage + " weights, expected " + stage + " (--" +
                             (stage == "stage1" ? "stage1" : "stage2") + ")");
  return meta;
}

nlohmann::json section(const nlohmann::json& config, const char* key) {
  return config.contains(key) ? config.at(key) : nlohmann::json::object();
}

}  // namespace

std::string write_model_file(const std::string& out, const nn::WorldModel& wm, const nn::Policy& policy,
                             const deploy::ChannelMap& map, const deploy::ModelInfo& info) {
  if (map.empty()) throw std::invalid_argument("write_model_file: empty channel map");
  std::vector<Tensor> keep;  // contiguous float32 copies the blobs point at
  std::vector<SafetensorsBlob> blobs;
  auto add = [&](const std::string& prefix, const std::vector<NamedTensor>& tensors) {
    for (const NamedTensor& t : tensors) {
      keep.push_back(t.tensor.detach().to(DType::F32).contiguous());
      const Tensor& c = keep.back();
      blobs.push_back(
          {prefix + t.name, "F32", std::vector<int64_t>(c.shape().begin(), c.shape().end()), c.raw_data()});
    }
  };
  keep.reserve(wm.state_dict().size() + policy.state_dict().size());
  add("world_model.", wm.state_dict());
  add("policy.", policy.state_dict());
  blobs.push_back({"channel_map.mean", "F32", {int64_t(map.dim)}, map.mean.data()});
  blobs.push_back(
      {"channel_map.components", "F32", {deploy::kAdapterChannels, int64_t(map.dim)}, map.components.data()});
  blobs.push_back({"channel_map.variance", "F64", {int64_t(map.variance.size())}, map.variance.data()});

  std::map<std::string, std::string> metadata = deploy::model_metadata(info);
  deploy::ModelChecksum sum;
  for (const SafetensorsBlob& b : blobs) {
    int64_t n = 1;
    for (int64_t d : b.shape) n *= d;
    sum.tensor(b.name, b.dtype, b.shape, b.data, uint64_t(n) * (std::string(b.dtype) == "F64" ? 8 : 4));
  }
  sum.metadata(metadata);
  metadata["checksum"] = sum.hex();
  write_safetensors(out, blobs, metadata, "wmvs export");
  return metadata["checksum"];
}

std::string export_model(const ExportRequest& r) {
  for (const auto& [flag, value] : {std::pair{"--stage1", &r.stage1},
                                    {"--stage2", &r.stage2},
                                    {"--features", &r.features},
                                    {"--out", &r.out}})
    if (value->empty()) throw std::invalid_argument(std::string("wmvs export: ") + flag + " is required");

  SafetensorsFile f1, f2;
  const CheckpointMeta m1 = checkpoint(r.stage1, "stage1", &f1);
  const CheckpointMeta m2 = checkpoint(r.stage2, "stage2", &f2);

  const auto reader = data::FeatureDatasetReader::open(r.features);
  const data::FeatureInfo& info = reader->info();
  const nlohmann::json fingerprint = dataset_fingerprint(info);
  check_fingerprint(m1.fingerprint, fingerprint, r.stage1 + " (against " + r.features + ")");
  nlohmann::json f2_data = m2.fingerprint;
  const std::string wm_hash = f2_data.value("world_model", "");
  f2_data.erase("world_model");
  check_fingerprint(f2_data, fingerprint, r.stage2 + " (against " + r.features + ")");
  if (wm_hash != file_hash(r.stage1))
    throw std::runtime_error(r.stage2 + ": trained against world model " + wm_hash + ", but " + r.stage1 +
                             " is " + file_hash(r.stage1) +
                             " (export the world model the policy was trained with)");
  if (!info.has_sigma) throw std::runtime_error(r.features + ": no sigma (labeling did not finish)");
  if (info.frame_width <= 0 || info.frame_height <= 0)
    throw std::runtime_error(r.features +
                             ": no frame size (frame_width/frame_height attributes; label it again)");

  deploy::ModelInfo mi;
  {
    ConfigReader model(section(m1.config, "model"), r.stage1 + " (stored config)", "model");
    mi.world_model = read_world_model_config(model);
    model.finish();
    ConfigReader policy(section(m2.config, "policy"), r.stage2 + " (stored config)", "policy");
    mi.policy = read_policy_config(policy);
    mi.policy.q_dim = mi.world_model.q_dim;
    mi.policy.action_dim = mi.world_model.action_dim;
    mi.predicted_error_gain = section(m2.config, "runtime").value("predicted_error_gain", true);
  }
  nn::WorldModel wm(mi.world_model, uint64_t(0));
  wm.load_state_dict(f1, true);
  nn::Policy policy(mi.policy, uint64_t(0));
  policy.load_state_dict(f2, true);

  const nlohmann::json label = nlohmann::json::parse(info.config_json);
  mi.sigma = info.sigma;
  mi.backbone = info.backbone;
  mi.perception = {{"backbone", label.value("backbone", nlohmann::json::object())},
                   {"tracker", label.value("tracker", nlohmann::json::object())},
                   {"segmenter", label.value("segmenter", nlohmann::json::object())}};
  mi.camera.width = int(info.frame_width), mi.camera.height = int(info.frame_height);
  mi.camera.fx = info.intrinsics[0], mi.camera.fy = info.intrinsics[1];
  mi.camera.cx = info.intrinsics[2], mi.camera.cy = info.intrinsics[3];
  mi.provenance = {{"stage1",
                    {{"weights", fs::path(r.stage1).filename().string()},
                     {"hash", file_hash(r.stage1)},
                     {"config", m1.config},
                     {"position", m1.position}}},
                   {"stage2",
                    {{"weights", fs::path(r.stage2).filename().string()},
                     {"hash", file_hash(r.stage2)},
                     {"config", m2.config},
                     {"position", m2.position}}},
                   {"features", {{"segmenter", info.segmenter}, {"fingerprint", fingerprint}}}};
  return write_model_file(r.out, wm, policy, info.channel_map, mi);
}

}  // namespace wm::train
