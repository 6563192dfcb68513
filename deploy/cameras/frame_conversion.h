#pragma once
// Shared by the camera sources: the size check against the configured intrinsics and the conversion of a
// decoded OpenCV image (BGR, gray or BGRA, 8 bit) into a Frame's RGB buffer.
#include <string>

#include <opencv2/core.hpp>

#include "deploy/types.h"

namespace wm::deploy::detail {

// Throws std::runtime_error naming `source`, the image size and the configured size when they differ: the
// model was trained at one resolution, so a silent resize would feed it a different camera.
void require_size(const cv::Mat& image, const Intrinsics& intrinsics, const std::string& source);

// Writes `decoded` into `rgb` as CV_8UC3 RGB, reusing rgb's buffer when it already has that size and type.
// Throws std::runtime_error naming `source` for a depth other than 8 bit or an unexpected channel count.
void to_rgb(const cv::Mat& decoded, cv::Mat& rgb, const std::string& source);

}  // namespace wm::deploy::detail
