#include "deploy/cameras/frame_conversion.h"

#include <stdexcept>

#include <opencv2/imgproc.hpp>

namespace wm::deploy::detail {

void require_size(const cv::Mat& image, const Intrinsics& intrinsics, const std::string& source) {
  if (image.cols == intrinsics.width && image.rows == intrinsics.height) return;
  throw std::runtime_error(source + ": frame is " + std::to_string(image.cols) + "x" +
                           std::to_string(image.rows) + " but the configured intrinsics are " +
                           std::to_string(intrinsics.width) + "x" + std::to_string(intrinsics.height) +
                           " (frames are not resized)");
}

void to_rgb(const cv::Mat& decoded, cv::Mat& rgb, const std::string& source) {
  if (decoded.depth() != CV_8U)
    throw std::runtime_error(source + ": expected 8-bit images, got OpenCV depth " +
                             std::to_string(decoded.depth()));
  // cvtColor calls rgb.create(), which keeps the buffer when size and type already match.
  switch (decoded.channels()) {
    case 3:
      cv::cvtColor(decoded, rgb, cv::COLOR_BGR2RGB);
      break;
    case 1:
      cv::cvtColor(decoded, rgb, cv::COLOR_GRAY2RGB);
      break;
    case 4:
      cv::cvtColor(decoded, rgb, cv::COLOR_BGRA2RGB);
      break;
    default:
      throw std::runtime_error(source + ": unexpected channel count " + std::to_string(decoded.channels()));
  }
}

}  // namespace wm::deploy::detail
