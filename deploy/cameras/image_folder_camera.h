#pragma once
// A Camera that replays a folder of images, e.g. frames saved from a run, for offline runtime tests.
#include <cstddef>
#include <string>
#include <vector>

#include <opencv2/core.hpp>

#include "deploy/camera.h"

namespace wm::deploy {

// Reads *.png, *.jpg and *.jpeg (extension case-insensitive) in lexicographic order of their file names, one
// per grab(); grab() returns false after the last. Frame i is stamped i · frame_period_s (s), so the replay
// has a fixed rate whatever the read speed. Every image must have the configured intrinsics' size.
//
// grab() writes into out.rgb's buffer when it already has the right size and type, so a caller that keeps a
// frame past the next grab() must clone it.
class ImageFolderCamera final : public Camera {
 public:
  // Throws std::runtime_error naming the folder when it is missing, not a folder or holds no image, and
  // std::invalid_argument when frame_period_s is not positive.
  ImageFolderCamera(const std::string& folder, const Intrinsics& intrinsics, double frame_period_s = 0.2);

  // Throws std::runtime_error naming the file when an image cannot be decoded, and naming the file and both
  // sizes when it has the wrong size.
  bool grab(Frame& out) override;
  Intrinsics intrinsics() const override { return intrinsics_; }

  const std::vector<std::string>& files() const { return files_; }
  size_t next_index() const { return next_; }
  // Replays from the first image again.
  void rewind() { next_ = 0; }

 private:
  Intrinsics intrinsics_;
  double frame_period_s_;
  std::vector<std::string> files_;
  size_t next_ = 0;
  cv::Mat decoded_;
};

}  // namespace wm::deploy
