#include "deploy/perception/perception_config.h"

#include <cmath>

#include "deploy/perception/oriented_gradient_backbone.h"
#include "nn/backbone/dinov2.h"

namespace wm::deploy {

BackboneConfig parse_backbone_config(ConfigReader& r) {
  BackboneConfig c;
  c.type = r.choice("type", {"oriented_gradients", "dinov2_vits14"}, std::string("oriented_gradients"));
  if (c.type == "oriented_gradients") {
    c.cell = r.number_in("cell", 2.0, 64.0, c.cell);
    c.orientation_sigma = r.number_in("orientation_sigma", 1.0, 128.0, c.orientation_sigma);
    c.orientation_weight = r.number_in("orientation_weight", 0.0, 0.9, c.orientation_weight);
    if (r.has("orientation_harmonics")) {
      c.orientation_harmonics.clear();
      for (double k : r.numbers("orientation_harmonics")) {
        if (k < 1 || k > 8 || k != std::floor(k))
          r.fail("orientation_harmonics", "harmonics are integers in 1..8");
        c.orientation_harmonics.push_back(int(k));
      }
      if (c.orientation_harmonics.empty()) r.fail("orientation_harmonics", "needs at least one harmonic");
    }
  } else {
    c.weights = r.string("weights");
    c.interpolation = r.choice("interpolation", {"original", "huggingface"}, c.interpolation);
  }
  r.finish();
  return c;
}

std::unique_ptr<nn::Backbone> make_backbone(const BackboneConfig& c) {
  if (c.type == "oriented_gradients") {
    OrientedGradientOptions o;
    o.cell = c.cell;
    o.orientation_sigma = c.orientation_sigma;
    o.orientation_weight = c.orientation_weight;
    o.orientation_harmonics = c.orientation_harmonics;
    return std::make_unique<OrientedGradientBackbone>(o);
  }
  nn::Dinov2Options o;
  o.interpolation = c.interpolation == "huggingface" ? nn::PosEmbedInterpolation::kHuggingFace
                                                     : nn::PosEmbedInterpolation::kOriginal;
  return std::make_unique<nn::Dinov2Backbone>(c.weights, o);
}

TrackerOptions parse_tracker_options(ConfigReader& r) {
  TrackerOptions t;
  const double sim = r.number_in("min_similarity", -1.0, 1.0, t.match.min_similarity);
  const double margin = r.number_in("min_margin", 0.0, 1.0, t.match.min_margin);
  t.match.min_similarity = sim;
  t.match.min_margin = margin;
  t.aligned_match.min_margin = t.direct_match.min_margin = margin;
  t.similarity.min_inliers = int(r.integer_in("min_inliers", 3, 1024, t.similarity.min_inliers));
  t.similarity.min_inlier_ratio = r.number_in("min_inlier_ratio", 0.0, 1.0, t.similarity.min_inlier_ratio);
  t.similarity.ransac_threshold_cells =
      r.number_in("ransac_threshold_cells", 0.05, 8.0, t.similarity.ransac_threshold_cells);
  t.search_margin = int(r.integer_in("search_margin", 0, 32, t.search_margin));
  t.photometric_refine = r.boolean("photometric_refine", t.photometric_refine);
  t.verify_below_inliers = int(r.integer_in("verify_below_inliers", 0, 1024, t.verify_below_inliers));
  t.switch_ratio = r.number_in("switch_ratio", 1.0, 100.0, t.switch_ratio);
  t.refine_homography =
      r.choice("refine_motion", {"affine", "homography"}, std::string("affine")) == "homography";
  t.refine_iterations = int(r.integer_in("refine_iterations", 1, 500, t.refine_iterations));
  t.refine_min_correlation = r.number_in("refine_min_correlation", -1.0, 1.0, t.refine_min_correlation);
  t.max_step_rotation_deg = r.number_in("max_step_rotation_deg", 0.0, 360.0, t.max_step_rotation_deg);
  if (r.has("association_rotations")) t.association_rotations = r.numbers("association_rotations");
  if (r.has("association_scales")) t.association_scales = r.numbers("association_scales");
  t.association_tilt = r.number_in("association_tilt", 0.2, 1.0, t.association_tilt);
  for (double s : t.association_scales)
    if (!(s > 0.1 && s < 10))
      throw ConfigError(r.where() + ": " + r.path("association_scales") + " must lie in (0.1, 10)");
  if (t.association_rotations.empty() || t.association_scales.empty())
    throw ConfigError(r.where() + ": association_rotations and association_scales need at least one value");
  r.finish();
  return t;
}

}  // namespace wm::deploy
