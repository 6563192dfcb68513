#include "deploy/perception/segmenter.h"

#include <stdexcept>

#include <opencv2/imgproc.hpp>

namespace wm::deploy {

cv::Mat RoiSegmenter::segment(const cv::Mat& goal_rgb, const cv::Rect& roi) const {
  if (goal_rgb.empty() || goal_rgb.type() != CV_8UC3)
    throw std::invalid_argument("RoiSegmenter: need a CV_8UC3 goal image");
  const cv::Rect r = roi & cv::Rect(0, 0, goal_rgb.cols, goal_rgb.rows);
  if (r.width < 8 || r.height < 8)
    throw std::invalid_argument("RoiSegmenter: region of interest (" + std::to_string(roi.x) + "," +
                                std::to_string(roi.y) + " " + std::to_string(roi.width) + "×" +
                                std::to_string(roi.height) + ") is empty or outside the frame");
  cv::Mat mask(goal_rgb.size(), CV_8U, cv::Scalar(0));
  if (iterations_ <= 0 || (r.width >= goal_rgb.cols - 2 && r.height >= goal_rgb.rows - 2)) {
    mask(r).setTo(255);  // nothing outside the box to learn the background from
    return mask;
  }
  cv::Mat bgr, labels, bgd, fgd;
  cv::cvtColor(goal_rgb, bgr, cv::COLOR_RGB2BGR);
  cv::setRNGSeed(0);  // GrabCut's GMM initialization draws from OpenCV's global RNG
  cv::grabCut(bgr, labels, r, bgd, fgd, iterations_, cv::GC_INIT_WITH_RECT);
  mask.setTo(255, (labels == cv::GC_FGD) | (labels == cv::GC_PR_FGD));
  // Keep the largest connected part: the target is one object.
  cv::Mat cc, stats, centroids;
  const int n = cv::connectedComponentsWithStats(mask, cc, stats, centroids, 8, CV_32S);
  int best = 0, best_area = 0;
  for (int i = 1; i < n; ++i)
    if (stats.at<int>(i, cv::CC_STAT_AREA) > best_area)
      best = i, best_area = stats.at<int>(i, cv::CC_STAT_AREA);
  if (best == 0) {
    mask(r).setTo(255);
    return mask;
  }
  // One solid region: the largest part, its holes (a printed marker, a logo) filled.
  const cv::Mat part = cc == best;
  std::vector<std::vector<cv::Point>> contours;
  cv::findContours(part, contours, cv::RETR_EXTERNAL, cv::CHAIN_APPROX_SIMPLE);
  mask.setTo(0);
  cv::drawContours(mask, contours, -1, cv::Scalar(255), cv::FILLED);
  return mask;
}

cv::Rect roi_around(const cv::Mat& mask, int margin) {
  const cv::Rect box = cv::boundingRect(mask);
  if (box.width == 0 || box.height == 0) return {};
  const cv::Rect grown(box.x - margin, box.y - margin, box.width + 2 * margin, box.height + 2 * margin);
  return grown & cv::Rect(0, 0, mask.cols, mask.rows);
}

}  // namespace wm::deploy
