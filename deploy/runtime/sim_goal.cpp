#include "deploy/runtime/sim_goal.h"

#include <stdexcept>

#include "deploy/perception/segmenter.h"

namespace wm::deploy {

GoalImage render_sim_goal(SimRig& rig, const JointVector& q_goal, const ModelInfo& info,
                          uint64_t frame_seed) {
  rig.sim_robot().reset(q_goal);
  RenderOutput goal = rig.render_now(frame_seed);
  if (cv::countNonZero(goal.target_mask) == 0)
    throw std::runtime_error("the target is not visible in the goal configuration's image");
  const nlohmann::json seg = info.perception.value("segmenter", nlohmann::json::object());
  const std::string type = seg.value("type", "roi");
  GoalImage out;
  out.rgb = goal.rgb;
  if (type == "simulator_mask") {
    out.mask = goal.target_mask;
  } else if (type == "roi") {
    out.mask = goal_mask_from_roi(goal.rgb, roi_around(goal.target_mask, seg.value("margin", 8)),
                                  seg.value("grabcut_iterations", 3));
  } else {
    throw std::runtime_error("model file: unknown goal segmenter '" + type + "'");
  }
  return out;
}

cv::Mat goal_mask_from_roi(const cv::Mat& goal_rgb, const cv::Rect& roi, int grabcut_iterations) {
  const cv::Rect frame(0, 0, goal_rgb.cols, goal_rgb.rows);
  if (roi.width <= 0 || roi.height <= 0 || (roi & frame) != roi)
    throw std::invalid_argument("goal ROI " + std::to_string(roi.x) + "," + std::to_string(roi.y) + "," +
                                std::to_string(roi.width) + "," + std::to_string(roi.height) +
                                " is empty or outside the " + std::to_string(goal_rgb.cols) + "×" +
                                std::to_string(goal_rgb.rows) + " goal image");
  return RoiSegmenter(grabcut_iterations).segment(goal_rgb, roi);
}

}  // namespace wm::deploy
