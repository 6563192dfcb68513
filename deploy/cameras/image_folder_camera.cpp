#include "deploy/cameras/image_folder_camera.h"

#include <algorithm>
#include <cctype>
#include <cmath>
#include <filesystem>
#include <stdexcept>

#include <opencv2/imgcodecs.hpp>

#include "deploy/cameras/frame_conversion.h"

namespace wm::deploy {
namespace {

bool is_image_file(const std::filesystem::path& p) {
  std::string ext = p.extension().string();
  std::transform(ext.begin(), ext.end(), ext.begin(), [](unsigned char c) { return char(std::tolower(c)); });
  return ext == ".png" || ext == ".jpg" || ext == ".jpeg";
}

}  // namespace

ImageFolderCamera::ImageFolderCamera(const std::string& folder, const Intrinsics& intrinsics,
                                     double frame_period_s)
    : intrinsics_(intrinsics), frame_period_s_(frame_period_s) {
  namespace fs = std::filesystem;
  if (!(frame_period_s > 0 && std::isfinite(frame_period_s)))
    throw std::invalid_argument("ImageFolderCamera: frame period " + std::to_string(frame_period_s) +
                                " s must be positive");
  std::error_code ec;
  if (!fs::exists(folder, ec))
    throw std::runtime_error("ImageFolderCamera: folder '" + folder + "' does not exist");
  if (!fs::is_directory(folder, ec))
    throw std::runtime_error("ImageFolderCamera: '" + folder + "' is not a folder");
  fs::directory_iterator it(folder, ec);
  if (ec) throw std::runtime_error("ImageFolderCamera: cannot list '" + folder + "': " + ec.message());
  for (const fs::directory_entry& entry : it)
    if (entry.is_regular_file(ec) && is_image_file(entry.path())) files_.push_back(entry.path().string());
  if (files_.empty())
    throw std::runtime_error("ImageFolderCamera: no .png, .jpg or .jpeg images in '" + folder + "'");
  // directory_iterator order is unspecified; the replay must be reproducible.
  std::sort(files_.begin(), files_.end());
}

bool ImageFolderCamera::grab(Frame& out) {
  if (next_ >= files_.size()) return false;
  const std::string& file = files_[next_];
  decoded_ = cv::imread(file, cv::IMREAD_COLOR);
  if (decoded_.empty()) throw std::runtime_error("ImageFolderCamera: cannot read image '" + file + "'");
  detail::require_size(decoded_, intrinsics_, "ImageFolderCamera '" + file + "'");
  detail::to_rgb(decoded_, out.rgb, "ImageFolderCamera '" + file + "'");
  out.stamp = double(next_) * frame_period_s_;
  ++next_;
  return true;
}

}  // namespace wm::deploy
