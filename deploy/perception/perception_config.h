#pragma once
// Perception settings from JSON (the "backbone" and "tracker" objects of configs/label/*.json and of the
// runtime config), and the backbone factory.
#include <memory>
#include <string>
#include <vector>

#include "core/config.h"
#include "deploy/perception/target_tracker.h"
#include "nn/backbone/backbone.h"

namespace wm::deploy {

struct BackboneConfig {
  std::string type = "oriented_gradients";  // or "dinov2_vits14"
  // oriented_gradients
  double cell = 10.0, orientation_sigma = 12.0;
  double orientation_weight = 0.0;  // see OrientedGradientOptions
  std::vector<int> orientation_harmonics = {1};
  // dinov2_vits14: a safetensors file (Hugging Face facebook/dinov2-small or original layout)
  std::string weights;
  std::string interpolation = "original";  // position-embedding resampling: "original" or "huggingface"
};

// {"type": "oriented_gradients", "cell": 10, "orientation_sigma": 12}
// {"type": "dinov2_vits14", "weights": "dinov2-small.safetensors", "interpolation": "original"}
BackboneConfig parse_backbone_config(ConfigReader& reader);
std::unique_ptr<nn::Backbone> make_backbone(const BackboneConfig& cfg);

// Every key optional (defaults: TrackerOptions): {"min_similarity", "min_margin", "min_inliers",
// "min_inlier_ratio", "ransac_threshold_cells", "search_margin", "photometric_refine", "refine_motion"
// ("affine" or "homography"), "refine_iterations",
// "refine_min_correlation", "max_step_rotation_deg", "verify_below_inliers", "switch_ratio",
// "association_rotations", "association_scales", "association_tilt"}
TrackerOptions parse_tracker_options(ConfigReader& reader);

}  // namespace wm::deploy
