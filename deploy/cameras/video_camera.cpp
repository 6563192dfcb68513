#include "deploy/cameras/video_camera.h"

#include <chrono>
#include <filesystem>
#include <stdexcept>

#include "deploy/cameras/frame_conversion.h"

namespace wm::deploy {

VideoCaptureCamera::VideoCaptureCamera(int device_index, const Intrinsics& intrinsics, const Clock* clock)
    : intrinsics_(intrinsics), clock_(clock), source_("video device " + std::to_string(device_index)) {
  error_prefix_ = "VideoCaptureCamera " + source_;
  if (!capture_.open(device_index)) throw std::runtime_error("VideoCaptureCamera: cannot open " + source_);
  request_live_settings();
}

VideoCaptureCamera::VideoCaptureCamera(const std::string& path_or_url, const Intrinsics& intrinsics,
                                       const Clock* clock)
    : intrinsics_(intrinsics), clock_(clock), source_("'" + path_or_url + "'") {
  error_prefix_ = "VideoCaptureCamera " + source_;
  std::error_code ec;
  is_file_ = std::filesystem::is_regular_file(path_or_url, ec);
  bool opened = false;
  try {
    opened = capture_.open(path_or_url);
  } catch (const cv::Exception& e) {
    // Some backends throw on names they cannot parse instead of reporting "not opened".
    throw std::runtime_error("VideoCaptureCamera: cannot open video file or stream " + source_ + ": " +
                             e.what());
  }
  if (!opened) {
    // A plain path that does not exist is the common mistake; URLs and pipelines are not files.
    const bool looks_like_path =
        path_or_url.find("://") == std::string::npos && path_or_url.find('!') == std::string::npos;
    const bool missing = looks_like_path && !std::filesystem::exists(path_or_url, ec);
    throw std::runtime_error("VideoCaptureCamera: cannot open video file or stream " + source_ +
                             (missing ? " (no such file)" : ""));
  }
  if (!is_file_) request_live_settings();
}

void VideoCaptureCamera::request_live_settings() {
  // Requests only: a backend that does not support a property ignores it, and grab() checks the size.
  capture_.set(cv::CAP_PROP_FRAME_WIDTH, intrinsics_.width);
  capture_.set(cv::CAP_PROP_FRAME_HEIGHT, intrinsics_.height);
  // The runtime wants the newest frame, not one queued behind older ones.
  capture_.set(cv::CAP_PROP_BUFFERSIZE, 1);
}

bool VideoCaptureCamera::grab(Frame& out) {
  if (!capture_.read(decoded_) || decoded_.empty()) return false;
  double stamp;
  if (is_file_)
    stamp = capture_.get(cv::CAP_PROP_POS_MSEC) / 1000.0;
  else if (clock_)
    stamp = clock_->now();
  else
    stamp = std::chrono::duration<double>(std::chrono::steady_clock::now().time_since_epoch()).count();
  detail::require_size(decoded_, intrinsics_, error_prefix_);
  detail::to_rgb(decoded_, out.rgb, error_prefix_);
  out.stamp = stamp;
  return true;
}

}  // namespace wm::deploy
