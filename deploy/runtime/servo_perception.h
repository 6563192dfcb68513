#pragma once
// Per-frame perception of the runtime (SPEC §5, §7): the frame's backbone descriptors, the target tracked
// causally against the goal image, and the adapter input (channel map of the descriptors + tracked mask)
// that the world model was trained on. The same backbone, tracker settings and channel map as the feature
// file the model was trained from (the model file carries them). No depth, tag or ground truth enters.
#include <memory>
#include <vector>

#include <opencv2/core.hpp>

#include "deploy/perception/target_tracker.h"
#include "deploy/runtime/frozen_model.h"

namespace wm::deploy {

class ServoPerception {
 public:
  virtual ~ServoPerception() = default;
  // The goal image's adapter input (model.input_floats() values), fixed once the goal is set.
  virtual const float* goal_input() const = 0;
  // Writes the frame's adapter input to `input` and returns whether the target estimate is reliable.
  virtual bool process(const cv::Mat& rgb, float* input) = 0;
};

class TrackerPerception final : public ServoPerception {
 public:
  // goal_rgb CV_8UC3 (RGB) and goal_mask CV_8U (non-zero on the target), both the model camera's size.
  // Throws when the model's backbone cannot be rebuilt here or its identity differs from the model's.
  TrackerPerception(const FrozenModel& model, const cv::Mat& goal_rgb, const cv::Mat& goal_mask);
  const float* goal_input() const override { return goal_input_.data(); }
  // The first frame is associated over the full frame; later frames are tracked causally.
  bool process(const cv::Mat& rgb, float* input) override;
  const TrackResult& last() const { return tracker_->last(); }

 private:
  const FrozenModel& model_;
  std::unique_ptr<nn::Backbone> backbone_;
  std::unique_ptr<TargetTracker> tracker_;
  std::vector<float> goal_input_, scratch_;
  bool associated_ = false;
};

}  // namespace wm::deploy
