#pragma once
// The weight-free default backbone: dense, rotation-normalized histograms of oriented gradients (in the
// spirit of SIFT/DAISY), one descriptor per grid cell, computed on the frame at its native size.
//
// Per cell centre: the dominant gradient orientation φ over a Gaussian window fixes a local frame; the
// descriptor is a 4×4 grid of 8-bin orientation histograms sampled in that rotated frame, with angles
// measured relative to φ, so rotating the target in the image plane rotates the frame with it and leaves
// the descriptor unchanged. Histograms come from orientation channels (gradient magnitude soft-binned by
// angle) blurred once per frame, so a descriptor is 128 bilinear look-ups rather than a loop over pixels.
// SIFT's normalize → clip → renormalize makes it robust to lighting and exposure. A per-cell contrast
// term lets textureless cells (plain board, wall) stay near each other but far from textured cells.
#include <string>
#include <vector>

#include <opencv2/core.hpp>

#include "nn/backbone/backbone.h"

namespace wm::deploy {

struct OrientedGradientOptions {
  double cell = 10.0;               // px at 640×480: spacing of the 4×4 histogram cells (scaled with width)
  double orientation_sigma = 12.0;  // px at 640×480: Gaussian window that fixes φ
  int orientation_channels = 16;    // angle bins of the channel maps (22.5°)
  double clip = 0.2;                // SIFT clipping of normalized histogram entries
  // w > 0 appends w·(cos φ, sin φ) of the cell's dominant orientation to the unit histogram, scaled by
  // √(1 − w²) so the descriptor stays unit length. The histogram is rotation-invariant; this part is not:
  // a model reading the descriptors (the world model's adapter, through the channel map) can then see
  // in-plane rotation, as it can with DINOv2's features, while matching changes little for small w
  // (cosine similarity moves by at most 2w² between opposite orientations).
  double orientation_weight = 0.0;
  // Which harmonics k of φ the orientation part holds, as (cos kφ, sin kφ) pairs sharing the weight w.
  // The first harmonic of a symmetric target's edges cancels when pooled over it (a rectangle's edge
  // normals point four ways); its 4th harmonic adds up, and turns by 4θ when the target turns by θ.
  std::vector<int> orientation_harmonics = {1};
};

class OrientedGradientBackbone final : public nn::Backbone {
 public:
  explicit OrientedGradientBackbone(OrientedGradientOptions options = {});
  int dim() const override {
    return 4 * 4 * 8 + (opt_.orientation_weight > 0 ? 2 * int(opt_.orientation_harmonics.size()) : 0);
  }
  std::string identity() const override;
  void describe(const nn::RgbView& rgb, float* out) override;
  bool accepts_any_size() const override { return true; }

 private:
  OrientedGradientOptions opt_;
  // Scratch kept between frames (same-size frames reuse every buffer).
  cv::Mat gray_, small_, gx_, gy_;
  cv::Mat channels_, pooled_, blurred_;  // (h, w, B) interleaved orientation channels
};

}  // namespace wm::deploy
