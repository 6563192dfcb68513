#include "train/vsnet_estimator.h"

#include <cmath>
#include <filesystem>
#include <stdexcept>

#include <opencv2/imgproc.hpp>

#include "core/autograd.h"
#include "core/fnv1a.h"
#include "core/safetensors.h"

namespace wm::train {

namespace {

// FNV-1a over every tensor's name, shape and float bytes, in state-dict order: a flipped byte in the data
// buffer (which the safetensors header cannot notice) changes it.
std::string weights_checksum(const std::vector<NamedTensor>& tensors) {
  Fnv1a64 h;
  for (const NamedTensor& t : tensors) {
    h.add(t.name.data(), t.name.size());
    const Tensor c = t.tensor.contiguous();
    for (int d = 0; d < c.dim(); ++d) {
      const int64_t s = c.size(d);
      h.add(&s, sizeof s);
    }
    h.add(c.raw_data(), size_t(c.numel()) * dtype_size(c.dtype()));
  }
  return h.hex();
}

nlohmann::json pose_json(const deploy::Pose& p) {
  nlohmann::json rows = nlohmann::json::array();
  for (int r = 0; r < 4; ++r)
    for (int c = 0; c < 4; ++c) rows.push_back(p.matrix()(r, c));
  return rows;
}

}  // namespace

std::vector<uint8_t> vsnet_downscale(const cv::Mat& rgb, int64_t width, int64_t height) {
  if (rgb.empty() || rgb.type() != CV_8UC3)
    throw std::invalid_argument("vsnet_downscale: expected a CV_8UC3 RGB image, got " +
                                (rgb.empty() ? std::string("an empty image")
                                             : "type " + std::to_string(rgb.type()) + " with " +
                                                   std::to_string(rgb.channels()) + " channels"));
  cv::Mat small;
  cv::resize(rgb, small, cv::Size(int(width), int(height)), 0, 0, cv::INTER_AREA);
  const int64_t plane = width * height;
  std::vector<uint8_t> out(size_t(3 * plane));  // (3,H,W)
  for (int64_t y = 0; y < height; ++y) {
    const uint8_t* row = small.ptr<uint8_t>(int(y));
    for (int64_t x = 0; x < width; ++x)
      for (int c = 0; c < 3; ++c) out[size_t(c * plane + y * width + x)] = row[3 * x + c];
  }
  return out;
}

std::map<std::string, std::string> vsnet_weights_metadata(const VsNetWeightsInfo& info) {
  return {{"format", kVsNetFormat},
          {"version", std::to_string(kVsNetVersion)},
          {"model", nn::vsnet_config_json(info.model).dump()},
          {"frame_width", std::to_string(info.frame_width)},
          {"frame_height", std::to_string(info.frame_height)},
          {"flange_T_tool", pose_json(info.flange_T_tool).dump()},
          {"config", info.config.dump()},
          {"dataset", info.dataset.dump()},
          {"training", info.training.dump()}};
}

VsNetWeightsInfo read_vsnet_weights_metadata(const std::map<std::string, std::string>& m,
                                             const std::string& path) {
  auto get = [&](const char* key) -> const std::string& {
    auto it = m.find(key);
    if (it == m.end())
      throw std::runtime_error(path + ": not a VSNet weights file (no '" + key + "' metadata)");
    return it->second;
  };
  if (get("format") != kVsNetFormat)
    throw std::runtime_error(path + ": format '" + get("format") + "', expected '" + kVsNetFormat + "'");
  if (get("version") != std::to_string(kVsNetVersion))
    throw std::runtime_error(path + ": VSNet weights version " + get("version") +
                             ", this build reads version " + std::to_string(kVsNetVersion));
  VsNetWeightsInfo info;
  try {
    info.model = nn::vsnet_config_from_json(nlohmann::json::parse(get("model")), path);
    info.frame_width = std::stoi(get("frame_width"));
    info.frame_height = std::stoi(get("frame_height"));
    const std::vector<double> T = nlohmann::json::parse(get("flange_T_tool")).get<std::vector<double>>();
    if (T.size() != 16) throw std::runtime_error("flange_T_tool: expected 16 numbers");
    for (int r = 0; r < 4; ++r)
      for (int c = 0; c < 4; ++c) info.flange_T_tool.matrix()(r, c) = T[size_t(r * 4 + c)];
    info.config = nlohmann::json::parse(get("config"));
    info.dataset = nlohmann::json::parse(get("dataset"));
    info.training = nlohmann::json::parse(get("training"));
  } catch (const std::runtime_error& e) {
    const std::string what = e.what();
    throw std::runtime_error(what.rfind(path, 0) == 0 ? what : path + ": malformed VSNet metadata: " + what);
  } catch (const std::exception& e) {
    throw std::runtime_error(path + ": malformed VSNet metadata: " + e.what());
  }
  if (info.frame_width <= 0 || info.frame_height <= 0)
    throw std::runtime_error(path + ": malformed VSNet metadata: frame size " +
                             std::to_string(info.frame_width) + "x" + std::to_string(info.frame_height));
  return info;
}

void save_vsnet_weights(const std::string& path, const nn::VsNet& net, const VsNetWeightsInfo& info) {
  std::map<std::string, std::string> meta = vsnet_weights_metadata(info);
  const std::vector<NamedTensor> tensors = net.state_dict();
  meta["checksum"] = weights_checksum(tensors);
  save_safetensors(path, tensors, meta);
}

VsnetEstimator VsnetEstimator::load(const std::string& path) {
  if (!std::filesystem::exists(path))
    throw std::runtime_error(path + ": no such file (train it with wmvs train-vsnet)");
  const SafetensorsFile f = load_safetensors(path);
  VsnetEstimator e;
  e.path_ = path;
  e.info_ = read_vsnet_weights_metadata(f.metadata, path);
  e.net_ = std::make_shared<nn::VsNet>(e.info_.model, 0);
  load_into(f, e.net_->state_dict(), true, path);
  auto it = f.metadata.find("checksum");
  if (it == f.metadata.end())
    throw std::runtime_error(path + ": not a VSNet weights file (no 'checksum' metadata)");
  const std::string actual = weights_checksum(e.net_->state_dict());
  if (actual != it->second)
    throw std::runtime_error(path + ": corrupted: the weights' checksum is " + actual +
                             ", the file records " + it->second);
  e.net_->eval();
  e.net_->freeze();
  return e;
}

Tensor VsnetEstimator::image_features(const cv::Mat& rgb, const char* what) const {
  if (rgb.empty() || rgb.type() != CV_8UC3)
    throw std::invalid_argument(std::string("VsnetEstimator: the ") + what + " image must be CV_8UC3 RGB");
  if (rgb.cols != info_.frame_width || rgb.rows != info_.frame_height)
    throw std::invalid_argument(std::string("VsnetEstimator: the ") + what + " image is " +
                                std::to_string(rgb.cols) + "x" + std::to_string(rgb.rows) + ", " + path_ +
                                " was trained on " + std::to_string(info_.frame_width) + "x" +
                                std::to_string(info_.frame_height) + " frames");
  const nn::VsNetConfig& c = info_.model;
  const std::vector<uint8_t> small = vsnet_downscale(rgb, c.image_width, c.image_height);
  return net_->features(nn::vsnet_input({small.data()}, c.image_height, c.image_width));  // (1,F)
}

void VsnetEstimator::set_goal(const cv::Mat& goal_rgb) {
  NoGradGuard no_grad;
  goal_features_ = image_features(goal_rgb, "goal");
}

deploy::Pose VsnetEstimator::predict(const cv::Mat& current_rgb) const {
  if (!has_goal()) throw std::logic_error("VsnetEstimator::predict: call set_goal first");
  NoGradGuard no_grad;
  const nn::VsNetOutput o = net_->head(image_features(current_rgb, "current"), goal_features_);
  const std::vector<double> t = o.t.to_vector(), q = o.q.to_vector();
  for (double v : t)
    if (!std::isfinite(v)) throw std::runtime_error("VsnetEstimator: non-finite prediction (" + path_ + ")");
  for (double v : q)
    if (!std::isfinite(v)) throw std::runtime_error("VsnetEstimator: non-finite prediction (" + path_ + ")");
  return vsnet_pose(t.data(), q.data(), info_.model.translation_unit);
}

deploy::Pose vsnet_pose(const double t[3], const double q[4], double unit) {
  Eigen::Quaterniond r(q[0], q[1], q[2], q[3]);
  r.normalize();
  deploy::Pose p = deploy::Pose::Identity();
  p.linear() = r.toRotationMatrix();
  p.translation() = Eigen::Vector3d(t[0], t[1], t[2]) * unit;
  return p;
}

}  // namespace wm::train
