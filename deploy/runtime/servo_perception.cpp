#include "deploy/runtime/servo_perception.h"

#include <stdexcept>

#include "core/config.h"
#include "deploy/perception/perception_config.h"

namespace wm::deploy {

TrackerPerception::TrackerPerception(const FrozenModel& model, const cv::Mat& goal_rgb,
                                     const cv::Mat& goal_mask)
    : model_(model) {
  const ModelInfo& info = model.info();
  const nn::WorldModelConfig& m = info.world_model;
  if (m.in_channels != kAdapterInputChannels || m.image_size != 32 ||
      model.channel_map().dim < kAdapterChannels)
    throw std::runtime_error("the model reads " + std::to_string(m.in_channels) + "×" +
                             std::to_string(m.image_size) + "² inputs; the runtime's perception makes " +
                             std::to_string(kAdapterInputChannels) + "×32²");
  ConfigReader perception(info.perception, "model file (perception)");
  ConfigReader b = perception.child("backbone");
  backbone_ = make_backbone(parse_backbone_config(b));
  b.finish();
  if (backbone_->identity() != info.backbone)
    throw std::runtime_error("the backbone built here is " + backbone_->identity() +
                             ", the model was trained on " + info.backbone + " features");
  if (backbone_->dim() != model.channel_map().dim)
    throw std::runtime_error("backbone descriptors have " + std::to_string(backbone_->dim()) +
                             " channels, the model's channel map " + std::to_string(model.channel_map().dim));
  ConfigReader t = perception.child("tracker", true);
  const TrackerOptions options = parse_tracker_options(t);
  t.finish();
  if (goal_rgb.cols != info.camera.width || goal_rgb.rows != info.camera.height)
    throw std::invalid_argument("goal image is " + std::to_string(goal_rgb.cols) + "×" +
                                std::to_string(goal_rgb.rows) + ", the model was trained on " +
                                std::to_string(info.camera.width) + "×" + std::to_string(info.camera.height) +
                                " frames");
  tracker_ = std::make_unique<TargetTracker>(*backbone_, info.camera, options);
  tracker_->set_goal(goal_rgb, goal_mask);
  goal_input_.assign(size_t(model.input_floats()), 0.0f);
  scratch_.assign(size_t(model.channel_map().dim), 0.0f);
  model.channel_map().adapter_input(tracker_->goal_descriptors(), tracker_->goal_grid_mask(),
                                    goal_input_.data(), scratch_.data());
}

bool TrackerPerception::process(const cv::Mat& rgb, float* input) {
  const ModelInfo& info = model_.info();
  if (rgb.cols != info.camera.width || rgb.rows != info.camera.height || rgb.type() != CV_8UC3)
    throw std::invalid_argument("frame is " + std::to_string(rgb.cols) + "×" + std::to_string(rgb.rows) +
                                ", the model was trained on " + std::to_string(info.camera.width) + "×" +
                                std::to_string(info.camera.height) + " RGB frames");
  const TrackResult& r = associated_ ? tracker_->track(rgb) : tracker_->associate(rgb);
  associated_ = true;
  model_.channel_map().adapter_input(tracker_->current_descriptors(), r.grid_mask, input, scratch_.data());
  return r.reliable;
}

}  // namespace wm::deploy
