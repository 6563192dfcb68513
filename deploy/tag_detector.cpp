#include "deploy/tag_detector.h"

#include <algorithm>
#include <stdexcept>
#include <string>
#include <vector>

#include <opencv2/aruco.hpp>
#include <opencv2/calib3d.hpp>
#include <opencv2/core/eigen.hpp>
#include <opencv2/imgproc.hpp>

namespace wm::deploy {

TagDetector::TagDetector(const Intrinsics& intrinsics, double tag_size, int tag_id)
    : intrinsics_(intrinsics), tag_size_(tag_size), tag_id_(tag_id) {
  if (!(tag_size > 0))
    throw std::invalid_argument("TagDetector: tag_size " + std::to_string(tag_size) + " must be > 0");
}

std::optional<TagDetection> TagDetector::detect(const cv::Mat& rgb) const {
  cv::Mat gray;
  if (rgb.type() == CV_8UC3)
    cv::cvtColor(rgb, gray, cv::COLOR_RGB2GRAY);
  else if (rgb.type() == CV_8UC1)
    gray = rgb;
  else
    throw std::invalid_argument("TagDetector::detect: expected CV_8UC3 or CV_8UC1, got type " +
                                std::to_string(rgb.type()));
  static const cv::Ptr<cv::aruco::Dictionary> dict =
      cv::aruco::getPredefinedDictionary(cv::aruco::DICT_APRILTAG_36h11);
  cv::Ptr<cv::aruco::DetectorParameters> params = cv::aruco::DetectorParameters::create();
  // Small, tilted tags (down to ~14 px a side at 1.6 m and 50°): finer threshold windows and more
  // samples per cell when reading the bits.
  params->adaptiveThreshWinSizeMin = 3;
  params->adaptiveThreshWinSizeMax = 33;
  params->adaptiveThreshWinSizeStep = 5;
  params->minMarkerPerimeterRate = 0.02;
  params->perspectiveRemovePixelPerCell = 8;
  params->perspectiveRemoveIgnoredMarginPerCell = 0.2;
  params->cornerRefinementMethod = cv::aruco::CORNER_REFINE_SUBPIX;
  params->cornerRefinementWinSize = 3;
  params->cornerRefinementMaxIterations = 50;
  params->cornerRefinementMinAccuracy = 0.01;
  std::vector<std::vector<cv::Point2f>> corners, rejected;
  std::vector<int> ids;
  auto found = [&] { return std::find(ids.begin(), ids.end(), tag_id_) != ids.end(); };
  cv::aruco::detectMarkers(gray, dict, corners, ids, params, rejected);
  if (!found()) {
    // Fallback for small or oblique tags whose bits the contour path misreads: detect on a 2× upsampled
    // image and map the (sub-pixel refined) corners back, pixel centres at integer coordinates.
    cv::Mat up;
    cv::resize(gray, up, cv::Size(), 2.0, 2.0, cv::INTER_LINEAR);
    params->cornerRefinementWinSize = 5;
    cv::aruco::detectMarkers(up, dict, corners, ids, params, rejected);
    for (auto& quad : corners)
      for (auto& p : quad) p = cv::Point2f((p.x + 0.5f) * 0.5f - 0.5f, (p.y + 0.5f) * 0.5f - 0.5f);
  }
  for (size_t i = 0; i < ids.size(); ++i) {
    if (ids[i] != tag_id_) continue;
    TagDetection det;
    std::vector<cv::Point2d> img(4);
    for (int k = 0; k < 4; ++k) det.corners[k] = img[k] = cv::Point2d(corners[i][k].x, corners[i][k].y);
    const double s = tag_size_ / 2;
    std::vector<cv::Point3d> obj = {{-s, s, 0}, {s, s, 0}, {s, -s, 0}, {-s, -s, 0}};
    cv::Matx33d K(intrinsics_.fx, 0, intrinsics_.cx, 0, intrinsics_.fy, intrinsics_.cy, 0, 0, 1);
    cv::Mat rvec, tvec;
    if (!cv::solvePnP(obj, img, K, cv::noArray(), rvec, tvec, false, cv::SOLVEPNP_IPPE_SQUARE))
      return std::nullopt;
    cv::Mat R;
    cv::Rodrigues(rvec, R);
    Eigen::Matrix3d Re;
    cv::cv2eigen(R, Re);
    det.camera_T_tag = Pose::Identity();
    det.camera_T_tag.linear() = Re;
    det.camera_T_tag.translation() =
        Eigen::Vector3d(tvec.at<double>(0), tvec.at<double>(1), tvec.at<double>(2));
    return det;
  }
  return std::nullopt;
}

}  // namespace wm::deploy
