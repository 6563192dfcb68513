#pragma once
// The paper's baselines (SPEC §9, paper §IV-B) as trial methods, each a deploy::VisualController behind the
// same servo loop, motion limits, watchdogs, trial set, evaluator and report as WM-VS. What each may read
// follows the paper's Table I, and each controller states it:
//   moment-vs  Moment-VS (ViSP): its own AprilTag detection in the RGB frame (tag geometry: corners + PnP).
//   ibvs       classic 4-point IBVS on the same detections (the textbook reference).
//   vit-vs     ViT-VS-E2H: dense descriptors of RGB, depth from the RGB-D camera's depth image.
//   vsnet      VSNet-E2H: a Siamese network on RGB (trained by `wmvs train-vsnet`).
// All four command the arm through the eye-to-hand calibration (camera extrinsics) and the arm's Jacobian.
// None reads the simulator's ground truth; the goal joint state only places the arm for the goal render,
// as for WM-VS.
#include <memory>
#include <string>

#include <nlohmann/json.hpp>

#include "deploy/baselines/dense_correspondence_vs.h"
#include "deploy/baselines/image_law_controller.h"
#include "deploy/baselines/moment_vs.h"
#include "deploy/baselines/relative_pose_controller.h"
#include "deploy/perception/perception_config.h"
#include "train/trials.h"

namespace wm::train {

struct BaselineConfig {
  std::string method;  // "moment-vs", "ibvs", "vit-vs", "vsnet"
  std::string description;
  double lambda = 0.4;    // image laws' gain (1/s), SPEC §9
  double damping = 0.01;  // Jacobian pseudo-inverse damping
  deploy::CartesianBounds bounds;
  deploy::MomentInvariants invariants = deploy::MomentInvariants::kSxSy;  // moment-vs
  deploy::BackboneConfig backbone;                                        // vit-vs
  deploy::DenseCorrespondenceVsOptions dense;                             // vit-vs (its gain is `lambda`)
  deploy::RelativePoseControlConfig pose;                                 // vsnet (its bounds are `bounds`)
  std::string weights;  // vsnet: the `wmvs train-vsnet` weights file
  nlohmann::json json;  // as read, for the report
};

// configs/baselines/<name>.json, strictly (unknown keys and impossible values refused by name):
// {"method", "description", "lambda", "damping", "bounds": {"max_linear_m_s", "max_angular_rad_s"},
//  "moment_vs": {"invariants": "sx_sy" | "px_py"},
//  "vit_vs": {"backbone": {...}, "min_similarity", "max_correspondences", "min_correspondences", "subcell",
//             "min_depth", "max_depth", "min_depth_coverage", "robust_iterations", "robust_weight": "huber" |
//             "tukey", "huber_k", "tukey_c"},
//  "vsnet": {"weights", "gain", "max_step_m", "max_step_deg"}}
BaselineConfig parse_baseline_config(const std::string& text, const std::string& where);
BaselineConfig load_baseline_config(const std::string& path);

// "Moment-VS", "IBVS (4 points)", "ViT-VS-E2H", "VSNet-E2H": the report's row name.
std::string baseline_display_name(const std::string& method);

// The trial method of a baseline. Throws std::invalid_argument naming what is missing (e.g. vsnet weights).
std::unique_ptr<TrialMethod> make_baseline_method(const BaselineConfig& cfg);

// The controller of a baseline for one goal image on a rig with `scene`'s camera; what make_baseline_method's
// trials use, exposed for tests. goal_rgb: CV_8UC3 RGB; goal_depth: CV_32F metres, the RGB-D camera's depth
// of the goal image (vit-vs only, optional; ignored by the others). Throws when the goal is unusable for
// the method (e.g. no tag found by the baseline's own detector).
std::unique_ptr<deploy::VisualController> make_baseline_controller(const BaselineConfig& cfg,
                                                                   const deploy::SceneConfig& scene,
                                                                   const deploy::RM75Kinematics& kinematics,
                                                                   const cv::Mat& goal_rgb,
                                                                   const cv::Mat& goal_depth = cv::Mat());

}  // namespace wm::train
