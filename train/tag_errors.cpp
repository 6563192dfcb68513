#include "train/tag_errors.h"

#include <cmath>
#include <numbers>
#include <stdexcept>
#include <string>
#include <vector>

#include <opencv2/calib3d.hpp>
#include <opencv2/core/eigen.hpp>

namespace wm::train {

double corner_rmse_px(const TagCorners& current, const TagCorners& goal) {
  double sum_sq = 0;
  for (size_t i = 0; i < current.size(); ++i) {
    const cv::Point2d d = current[i] - goal[i];
    sum_sq += d.dot(d);
  }
  return std::sqrt(sum_sq / double(current.size()));
}

double normalized_tag_error(const TagCorners& current, const TagCorners& goal,
                            const deploy::Intrinsics& intrinsics) {
  // cx, cy cancel in the difference; only the focal lengths scale it.
  double sum_sq = 0;
  for (size_t i = 0; i < current.size(); ++i) {
    const double du = (current[i].x - goal[i].x) / intrinsics.fx;
    const double dv = (current[i].y - goal[i].y) / intrinsics.fy;
    sum_sq += du * du + dv * dv;
  }
  return std::sqrt(sum_sq);
}

PoseError pose_error(const deploy::Pose& current, const deploy::Pose& goal) {
  PoseError e;
  e.translation_mm = 1000.0 * (current.translation() - goal.translation()).norm();
  // Through the quaternion, not acos((tr − 1)/2): acos loses precision near 0° and 180°.
  const Eigen::Matrix3d relative = current.linear() * goal.linear().transpose();
  e.rotation_deg = Eigen::AngleAxisd(relative).angle() * 180.0 / std::numbers::pi;
  return e;
}

deploy::Pose tag_pose_from_corners(const TagCorners& corners, const deploy::Intrinsics& intrinsics,
                                   double tag_side_m) {
  if (!(tag_side_m > 0))
    throw std::invalid_argument("tag_pose_from_corners: tag side " + std::to_string(tag_side_m) +
                                " m must be > 0");
  // IPPE_SQUARE requires exactly this object-point order, which is also aruco's corner order.
  const double s = tag_side_m / 2;
  const std::vector<cv::Point3d> object = {{-s, s, 0}, {s, s, 0}, {s, -s, 0}, {-s, -s, 0}};
  const std::vector<cv::Point2d> image(corners.begin(), corners.end());
  const cv::Matx33d K(intrinsics.fx, 0, intrinsics.cx, 0, intrinsics.fy, intrinsics.cy, 0, 0, 1);
  cv::Mat rvec, tvec;
  if (!cv::solvePnP(object, image, K, cv::noArray(), rvec, tvec, false, cv::SOLVEPNP_IPPE_SQUARE))
    throw std::runtime_error("tag_pose_from_corners: solvePnP (IPPE_SQUARE) found no pose");
  // OpenCV 4.6's IPPE degenerates on an exactly fronto-parallel tag (a goal frame facing the camera): it
  // returned a pose 5° off with 0.14 px reprojection error on exact corners. LM from there reaches the exact
  // pose and cannot leave IPPE's basin, so it changes nothing elsewhere.
  cv::solvePnPRefineLM(object, image, K, cv::noArray(), rvec, tvec);
  if (!cv::checkRange(rvec) || !cv::checkRange(tvec))
    throw std::runtime_error("tag_pose_from_corners: PnP gave a non-finite pose");
  cv::Mat R;
  cv::Rodrigues(rvec, R);
  Eigen::Matrix3d R_eigen;
  cv::cv2eigen(R, R_eigen);
  deploy::Pose pose = deploy::Pose::Identity();
  pose.linear() = R_eigen;
  pose.translation() = Eigen::Vector3d(tvec.at<double>(0), tvec.at<double>(1), tvec.at<double>(2));
  return pose;
}

PoseError tag_pose_error(const TagCorners& current, const TagCorners& goal,
                         const deploy::Intrinsics& intrinsics, double tag_side_m) {
  return pose_error(tag_pose_from_corners(current, intrinsics, tag_side_m),
                    tag_pose_from_corners(goal, intrinsics, tag_side_m));
}

}  // namespace wm::train
