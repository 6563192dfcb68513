#pragma once
// The camera interface: the latest RGB frame and when it was taken.
#include <opencv2/core.hpp>

#include "deploy/types.h"

namespace wm::deploy {

struct Frame {
  cv::Mat rgb;  // CV_8UC3, RGB order, intrinsics().width × height
  // CV_32F camera-frame z in metres, 0 where nothing was measured. Only an RGB-D camera fills it (the
  // ViT-VS-E2H baseline's sensor); empty for every RGB camera, so an RGB-only method cannot read it.
  cv::Mat depth;
  double stamp = 0;
};

class Camera {
 public:
  virtual ~Camera() = default;
  // Fills `out` with the newest frame; false when none is available (end of a file, device error).
  virtual bool grab(Frame& out) = 0;
  virtual Intrinsics intrinsics() const = 0;
};

}  // namespace wm::deploy
