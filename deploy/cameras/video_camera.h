#pragma once
// A Camera over cv::VideoCapture: a V4L2 device, a video file, or a stream URL / GStreamer pipeline.
#include <string>

#include <opencv2/core.hpp>
#include <opencv2/videoio.hpp>

#include "deploy/camera.h"
#include "deploy/clock.h"

namespace wm::deploy {

// Frames must already have the configured intrinsics' size: grab() throws std::runtime_error naming both
// sizes otherwise, since the model was trained at one resolution and a silent resize would change the camera.
//
// Stamps (s):
//  * a video file (the path names an existing regular file): the frame's media time as the backend reports
//    it after the read (CAP_PROP_POS_MSEC / 1000; FFmpeg gives the frame's presentation time, 0 for the
//    first frame), so a recording replays with its own timing, however fast it is read;
//  * a live source (device index, /dev/video*, URL, pipeline): `clock->now()` when a clock is given (so the
//    stamps share the runtime's time base), else std::chrono::steady_clock seconds since its epoch, taken
//    right after the read returns.
//
// grab() writes into out.rgb's buffer when it already has the right size and type (like
// cv::VideoCapture::read), so a caller that keeps a frame past the next grab() must clone it.
class VideoCaptureCamera final : public Camera {
 public:
  // A capture device by index (V4L2 on Linux). The device is asked for the configured size; the size
  // check still applies to what it delivers. Throws std::runtime_error naming the index when it cannot open.
  VideoCaptureCamera(int device_index, const Intrinsics& intrinsics, const Clock* clock = nullptr);
  // A file path, URL or pipeline. Throws std::runtime_error naming it when it cannot open.
  VideoCaptureCamera(const std::string& path_or_url, const Intrinsics& intrinsics,
                     const Clock* clock = nullptr);

  // False at the end of a file or when a live source delivers no frame.
  bool grab(Frame& out) override;
  Intrinsics intrinsics() const override { return intrinsics_; }

  const std::string& source() const { return source_; }
  bool is_file() const { return is_file_; }

 private:
  void request_live_settings();

  Intrinsics intrinsics_;
  const Clock* clock_;
  std::string source_;        // "video device 0" or the quoted path
  std::string error_prefix_;  // built once, so grab() does not allocate it per frame
  bool is_file_ = false;
  cv::VideoCapture capture_;
  cv::Mat decoded_;  // BGR as read, reused across grabs
};

}  // namespace wm::deploy
