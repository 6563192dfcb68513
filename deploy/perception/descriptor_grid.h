#pragma once
// A frame's 32×32 descriptor grid and where each cell sits in the frame, independent of the backbone.
#include <vector>

#include <opencv2/core.hpp>

#include "nn/backbone/backbone.h"

namespace wm::deploy {

inline constexpr int kGrid = nn::kBackboneGrid;
inline constexpr int kCells = kGrid * kGrid;

struct DescriptorGrid {
  int dim = 0;
  int frame_width = 0, frame_height = 0;  // px of the frame the grid describes
  std::vector<float> data;                // (32,32,dim), each descriptor L2-normalized

  const float* cell(int index) const { return data.data() + size_t(index) * size_t(dim); }
  // Centre of cell (gy, gx) in frame pixels.
  cv::Point2d centre(int index) const {
    return {(index % kGrid + 0.5) * frame_width / kGrid - 0.5,
            (index / kGrid + 0.5) * frame_height / kGrid - 0.5};
  }
  double cell_width() const { return double(frame_width) / kGrid; }
  double cell_height() const { return double(frame_height) / kGrid; }
};

// Runs the backbone on an RGB frame (CV_8UC3, RGB order), resizing it to 448×448 first unless the backbone
// samples frames natively. `scratch` holds the resized copy between calls.
void describe_frame(nn::Backbone& backbone, const cv::Mat& rgb, DescriptorGrid& out, cv::Mat& scratch);

// Fraction of each grid cell covered by a full-resolution mask (CV_8U, non-zero = target): (32,32).
void grid_coverage(const cv::Mat& mask, std::vector<float>& coverage);

}  // namespace wm::deploy
