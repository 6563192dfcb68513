#include "deploy/baselines/tag_features.h"

#include <cmath>
#include <stdexcept>
#include <string>
#include <vector>

#include <visp3/core/vpImage.h>
#include <visp3/core/vpImageConvert.h>
#include <visp3/detection/vpDetectorAprilTag.h>
#include <opencv2/calib3d.hpp>
#include <opencv2/imgproc.hpp>

namespace wm::deploy {

namespace {

// vpDetectorAprilTag::getPolygon() lists the corners as (TR, TL, BL, BR) of the bitmap (checked against
// OpenCV aruco on warped and rendered markers, tests/test_geometric_vs.cpp); kFromVisp[k] is the ViSP index
// of our corner k in TagObservation order (TL, TR, BR, BL).
constexpr std::array<int, 4> kFromVisp = {1, 0, 3, 2};
// The AprilTag library puts pixel centres at half-integer coordinates (a pixel spans [i, i+1]); ours, like
// OpenCV's, are at integers, so its corners come out shifted by +0.5 px in u and v.
constexpr double kVispPixelCentreOffset = 0.5;

}  // namespace

std::array<Eigen::Vector3d, 4> tag_corners_in_tag_frame(double tag_size) {
  const double h = tag_size / 2;
  return {Eigen::Vector3d(-h, h, 0), Eigen::Vector3d(h, h, 0), Eigen::Vector3d(h, -h, 0),
          Eigen::Vector3d(-h, -h, 0)};
}

std::optional<Pose> tag_pose_from_corners(const std::array<Eigen::Vector2d, 4>& corners,
                                          const Intrinsics& intrinsics, double tag_size) {
  if (!(tag_size > 0))
    throw std::invalid_argument("tag_pose_from_corners: tag_size " + std::to_string(tag_size) +
                                " must be > 0");
  std::vector<cv::Point3d> object;
  std::vector<cv::Point2d> image;
  const auto model = tag_corners_in_tag_frame(tag_size);
  for (int k = 0; k < 4; ++k) {
    if (!corners[k].allFinite()) return std::nullopt;
    object.emplace_back(model[k].x(), model[k].y(), model[k].z());
    image.emplace_back(corners[k].x(), corners[k].y());
  }
  const cv::Matx33d K(intrinsics.fx, 0, intrinsics.cx, 0, intrinsics.fy, intrinsics.cy, 0, 0, 1);
  cv::Mat rvec, tvec;
  if (!cv::solvePnP(object, image, K, cv::noArray(), rvec, tvec, false, cv::SOLVEPNP_IPPE_SQUARE))
    return std::nullopt;
  cv::Mat R;
  cv::Rodrigues(rvec, R);
  Pose camera_T_tag = Pose::Identity();
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 3; ++c) camera_T_tag.linear()(r, c) = R.at<double>(r, c);
    camera_T_tag.translation()(r) = tvec.at<double>(r);
  }
  if (!camera_T_tag.matrix().allFinite() || camera_T_tag.translation().z() <= 0) return std::nullopt;
  return camera_T_tag;
}

Eigen::Vector3d tag_plane_inverse_depth(const Pose& camera_T_tag) {
  if (!camera_T_tag.matrix().allFinite())
    throw std::invalid_argument("tag_plane_inverse_depth: camera_T_tag is not finite");
  // Plane n·X = d with n the tag's z axis in the camera frame and d = n·t. For X = Z (x, y, 1):
  // Z n·(x, y, 1) = d, so 1/Z = (n_x x + n_y y + n_z) / d.
  const Eigen::Vector3d n = camera_T_tag.linear().col(2);
  const double d = n.dot(camera_T_tag.translation());
  if (!(std::abs(d) > 1e-9))
    throw std::invalid_argument(
        "tag_plane_inverse_depth: the tag plane passes through the camera centre (d = " + std::to_string(d) +
        " m)");
  return n / d;
}

std::string tag_observation_problem(const TagObservation& obs) {
  for (int k = 0; k < 4; ++k)
    if (!obs.corners[k].allFinite()) return "corner " + std::to_string(k) + " is not finite";
  if (!obs.camera_T_tag.matrix().allFinite()) return "camera_T_tag is not finite";
  const Eigen::Vector3d t = obs.camera_T_tag.translation();
  if (!(t.z() > 0))
    return "the tag centre is not in front of the camera (z = " + std::to_string(t.z()) + " m)";
  const Eigen::Vector3d n = obs.camera_T_tag.linear().col(2);
  if (!(std::abs(n.dot(t)) > 1e-9)) return "the tag plane passes through the camera centre";
  // Image y points down, so TL → TR → BR → BL turns the same way at every corner (positive z of the edge
  // cross products) and gives a positive shoelace area exactly when the printed face is seen.
  double twice_area = 0;
  for (int k = 0; k < 4; ++k) {
    const Eigen::Vector2d& a = obs.corners[k];
    const Eigen::Vector2d& b = obs.corners[(k + 1) % 4];
    const Eigen::Vector2d& c = obs.corners[(k + 2) % 4];
    const Eigen::Vector2d e1 = b - a, e2 = c - b;
    if (!(e1.x() * e2.y() - e1.y() * e2.x() > 0))
      return "corner polygon is not strictly convex in TL, TR, BR, BL order at corner " +
             std::to_string((k + 1) % 4) + " (degenerate, self-intersecting, mirrored or seen from the back)";
    twice_area += a.x() * b.y() - b.x() * a.y();
  }
  if (!(twice_area / 2 >= 1.0))
    return "corner polygon area " + std::to_string(twice_area / 2) + " px² is below 1 px²";
  return "";
}

struct BaselineTagDetector::Impl {
  vpDetectorAprilTag detector{vpDetectorAprilTag::TAG_36h11};
};

BaselineTagDetector::BaselineTagDetector(const Intrinsics& intrinsics, double tag_size, int tag_id)
    : impl_(std::make_unique<Impl>()), intrinsics_(intrinsics), tag_size_(tag_size), tag_id_(tag_id) {
  if (!(tag_size > 0))
    throw std::invalid_argument("BaselineTagDetector: tag_size " + std::to_string(tag_size) + " must be > 0");
  if (!(intrinsics.fx > 0 && intrinsics.fy > 0))
    throw std::invalid_argument("BaselineTagDetector: focal lengths (" + std::to_string(intrinsics.fx) +
                                ", " + std::to_string(intrinsics.fy) + ") must be > 0");
  // Full-resolution quad detection (no decimation): the tag can be ~15 px a side at the far end of the
  // workspace. One thread: the servo loop already owns the cores, and results stay deterministic.
  impl_->detector.setAprilTagQuadDecimate(1.0f);
  impl_->detector.setAprilTagNbThreads(1);
  impl_->detector.setAprilTagRefineEdges(true);
}

BaselineTagDetector::~BaselineTagDetector() = default;
BaselineTagDetector::BaselineTagDetector(BaselineTagDetector&&) noexcept = default;
BaselineTagDetector& BaselineTagDetector::operator=(BaselineTagDetector&&) noexcept = default;

std::optional<TagObservation> BaselineTagDetector::detect(const cv::Mat& image) {
  cv::Mat gray;
  if (image.type() == CV_8UC3)
    cv::cvtColor(image, gray, cv::COLOR_RGB2GRAY);
  else if (image.type() == CV_8UC1)
    gray = image;
  else
    throw std::invalid_argument("BaselineTagDetector::detect: expected CV_8UC3 (RGB) or CV_8UC1, got type " +
                                std::to_string(image.type()));
  if (gray.empty()) throw std::invalid_argument("BaselineTagDetector::detect: empty image");
  vpImage<unsigned char> I;
  vpImageConvert::convert(gray, I);
  if (!impl_->detector.detect(I)) return std::nullopt;
  const std::vector<int> ids = impl_->detector.getTagsId();
  for (size_t i = 0; i < impl_->detector.getNbObjects() && i < ids.size(); ++i) {
    if (ids[i] != tag_id_) continue;
    const std::vector<vpImagePoint>& polygon = impl_->detector.getPolygon(i);
    if (polygon.size() != 4) continue;
    TagObservation obs;
    for (int k = 0; k < 4; ++k) {
      const vpImagePoint& p = polygon[kFromVisp[k]];
      obs.corners[k] =
          Eigen::Vector2d(p.get_u() - kVispPixelCentreOffset, p.get_v() - kVispPixelCentreOffset);
    }
    std::optional<Pose> pose = tag_pose_from_corners(obs.corners, intrinsics_, tag_size_);
    if (!pose) return std::nullopt;
    obs.camera_T_tag = *pose;
    return obs;
  }
  return std::nullopt;
}

}  // namespace wm::deploy
