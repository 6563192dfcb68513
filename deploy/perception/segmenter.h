#pragma once
// Where the goal image's target region comes from (SPEC §5): a segmenter runs once per goal image.
// The default is a region of interest given once, as a user would draw it, refined to the object inside
// by GrabCut (colour models of the box's inside and outside). Only the goal image is ever segmented:
// every later frame's region comes from the TargetTracker.
#include <string>

#include <opencv2/core.hpp>

namespace wm::deploy {

class TargetSegmenter {
 public:
  virtual ~TargetSegmenter() = default;
  // goal_rgb CV_8UC3 (RGB) → CV_8U mask of the same size, 255 on the target.
  virtual cv::Mat segment(const cv::Mat& goal_rgb, const cv::Rect& roi) const = 0;
  virtual std::string name() const = 0;
};

// The ROI refined by GrabCut; `iterations` of GrabCut's EM (0 = the box itself).
class RoiSegmenter final : public TargetSegmenter {
 public:
  explicit RoiSegmenter(int iterations = 3) : iterations_(iterations) {}
  cv::Mat segment(const cv::Mat& goal_rgb, const cv::Rect& roi) const override;
  std::string name() const override { return "roi_grabcut(iterations=" + std::to_string(iterations_) + ")"; }

 private:
  int iterations_;
};

// The box a user would draw around a mask: its bounding rectangle grown by `margin` px on each side and
// clipped to the frame. (How the simulator "draws" the goal ROI from its rendered goal mask.)
cv::Rect roi_around(const cv::Mat& mask, int margin);

}  // namespace wm::deploy
