#pragma once
// AprilTag 36h11 detection and pose for EVALUATION ONLY. This is the external evaluator's measuring
// tool (ground truth on real frames, scoring of servoing runs): no model input, training target or
// controller may use it — the WM-VS system must servo from images alone.
#include <array>
#include <optional>

#include <opencv2/core.hpp>

#include "deploy/types.h"

namespace wm::deploy {

struct TagDetection {
  std::array<cv::Point2d, 4> corners;  // pixels, TL, TR, BR, BL of the marker bitmap (OpenCV aruco order)
  Pose camera_T_tag;  // camera←tag, tag frame: x right, y up (toward the bitmap's top), z out
};

class TagDetector {
 public:
  // `tag_size`: side of the black-bordered tag in metres.
  explicit TagDetector(const Intrinsics& intrinsics, double tag_size = 0.066125, int tag_id = 0);
  // `rgb`: CV_8UC3 in RGB order (or CV_8U grey). nullopt when tag `tag_id` is not found.
  std::optional<TagDetection> detect(const cv::Mat& rgb) const;

 private:
  Intrinsics intrinsics_;
  double tag_size_;
  int tag_id_;
};

}  // namespace wm::deploy
