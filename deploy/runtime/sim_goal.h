#pragma once
// The simulator's goal for the runtime and the closed-loop trials: the goal configuration rendered by the
// rig's camera, and its target region as the model's labeler made it (the model file's perception
// "segmenter": "simulator_mask" takes the rendered mask; "roi" draws a box around it, as a user would, and
// refines it by GrabCut). The goal joint state only places the arm for this one render: it never reaches
// the controller, which sees the goal image and its region.
#include <opencv2/core.hpp>

#include "deploy/runtime/model_file.h"
#include "deploy/sim/sim_rig.h"

namespace wm::deploy {

struct GoalImage {
  cv::Mat rgb;   // CV_8UC3, RGB
  cv::Mat mask;  // CV_8U, 255 on the target
};

// Leaves the arm at rest at q_goal; the caller resets it to the start afterwards.
GoalImage render_sim_goal(SimRig& rig, const JointVector& q_goal, const ModelInfo& info, uint64_t frame_seed);

// The goal region from a user's box: GrabCut inside `roi` (px) of the goal image.
cv::Mat goal_mask_from_roi(const cv::Mat& goal_rgb, const cv::Rect& roi, int grabcut_iterations = 3);

}  // namespace wm::deploy
