#pragma once
// Inference with a trained VSNet-E2H (nn/vsnet.h) for the baseline's runtime controller: load the weights
// file `wmvs train-vsnet` wrote, set the goal image once (its trunk features are kept), then predict the
// goal TCP pose in the current TCP frame from each current image, without a tape, in eval mode.
//
// Weights file (safetensors): the network's parameters under their module names, and metadata
//   format "wmvs-vsnet", version "1", model (the VsNetConfig as JSON, every key), frame_width/frame_height
//   (the camera frames it was trained on), flange_T_tool (4×4 row-major, the tool offset of the labels),
//   config (the training config), dataset, training (steps, epochs, best epoch).
#include <map>
#include <memory>
#include <string>
#include <vector>

#include <opencv2/core.hpp>

#include "deploy/types.h"
#include "nn/vsnet.h"

namespace wm::train {

inline constexpr const char* kVsNetFormat = "wmvs-vsnet";
inline constexpr int kVsNetVersion = 1;

// An RGB camera frame (CV_8UC3, RGB order) downscaled to width×height (area interpolation) as a (3,H,W)
// channel-major uint8 plane: the network's input before vsnet_input's normalization. Training caches
// exactly this, and the estimator computes it the same way.
std::vector<uint8_t> vsnet_downscale(const cv::Mat& rgb, int64_t width, int64_t height);

// The metadata a weights file needs besides the tensors.
struct VsNetWeightsInfo {
  nn::VsNetConfig model;
  int frame_width = 640, frame_height = 480;
  deploy::Pose flange_T_tool = deploy::Pose::Identity();
  nlohmann::json config = nlohmann::json::object();    // the training config
  nlohmann::json dataset = nlohmann::json::object();   // what it was trained on
  nlohmann::json training = nlohmann::json::object();  // steps, epochs, best epoch, …
};
std::map<std::string, std::string> vsnet_weights_metadata(const VsNetWeightsInfo& info);
// Checks format and version and parses every field; errors name the file.
VsNetWeightsInfo read_vsnet_weights_metadata(const std::map<std::string, std::string>& metadata,
                                             const std::string& path);
// Writes the network's state dict with the metadata, atomically (core/safetensors.h).
void save_vsnet_weights(const std::string& path, const nn::VsNet& net, const VsNetWeightsInfo& info);

class VsnetEstimator {
 public:
  // Reads a `wmvs train-vsnet` weights file (DIR/vsnet.safetensors). Throws std::runtime_error naming the
  // file for a missing, truncated or corrupted file, another format or version, and — naming the tensor —
  // a missing, unexpected or mis-shaped tensor.
  static VsnetEstimator load(const std::string& weights_path);

  // The desired image (CV_8UC3, RGB, the training frames' size). Its trunk features are computed here once.
  void set_goal(const cv::Mat& goal_rgb);
  bool has_goal() const { return goal_features_.defined(); }
  // The goal TCP pose in the current TCP frame, tool_current⁻¹ · tool_goal (metres), from the current image
  // (CV_8UC3, RGB). Throws std::logic_error before set_goal, std::invalid_argument for a wrong image.
  deploy::Pose predict(const cv::Mat& current_rgb) const;

  const VsNetWeightsInfo& info() const { return info_; }
  const std::string& path() const { return path_; }

 private:
  VsnetEstimator() = default;
  Tensor image_features(const cv::Mat& rgb, const char* what) const;
  std::string path_;
  VsNetWeightsInfo info_;
  std::shared_ptr<nn::VsNet> net_;
  Tensor goal_features_;  // (1,feature_dim)
};

// The pose a network output encodes: translation t·unit (metres), rotation from the unit quaternion w x y z.
deploy::Pose vsnet_pose(const double t[3], const double q[4], double translation_unit);

}  // namespace wm::train
