#include "deploy/perception/descriptor_grid.h"

#include <stdexcept>
#include <string>

#include <opencv2/imgproc.hpp>

namespace wm::deploy {

void describe_frame(nn::Backbone& backbone, const cv::Mat& rgb, DescriptorGrid& out, cv::Mat& scratch) {
  if (rgb.empty() || rgb.type() != CV_8UC3)
    throw std::invalid_argument(
        "describe_frame: need a CV_8UC3 RGB frame, got " +
        (rgb.empty() ? std::string("an empty image") : "type " + std::to_string(rgb.type())));
  const cv::Mat* src = &rgb;
  if (!backbone.accepts_any_size() && (rgb.cols != nn::kBackboneInput || rgb.rows != nn::kBackboneInput)) {
    // INTER_AREA: the downscale from 640×480 must average, not alias the tag's bit pattern.
    cv::resize(rgb, scratch, cv::Size(nn::kBackboneInput, nn::kBackboneInput), 0, 0, cv::INTER_AREA);
    src = &scratch;
  }
  out.dim = backbone.dim();
  out.frame_width = rgb.cols;
  out.frame_height = rgb.rows;
  out.data.resize(size_t(kCells) * size_t(out.dim));
  nn::RgbView view{src->data, src->cols, src->rows, int64_t(src->step)};
  backbone.describe(view, out.data.data());
}

void grid_coverage(const cv::Mat& mask, std::vector<float>& coverage) {
  if (mask.empty() || mask.type() != CV_8U) throw std::invalid_argument("grid_coverage: need a CV_8U mask");
  coverage.assign(size_t(kCells), 0.f);
  std::vector<int> col_cell(static_cast<size_t>(mask.cols));
  for (int x = 0; x < mask.cols; ++x) col_cell[size_t(x)] = std::min(kGrid - 1, x * kGrid / mask.cols);
  std::vector<int> count(static_cast<size_t>(kCells), 0), total(static_cast<size_t>(kCells), 0);
  for (int y = 0; y < mask.rows; ++y) {
    const uint8_t* r = mask.ptr<uint8_t>(y);
    const int base = std::min(kGrid - 1, y * kGrid / mask.rows) * kGrid;
    for (int x = 0; x < mask.cols; ++x) {
      const int c = base + col_cell[size_t(x)];
      ++total[size_t(c)];
      count[size_t(c)] += r[x] != 0;
    }
  }
  for (int c = 0; c < kCells; ++c)
    coverage[size_t(c)] = total[size_t(c)] > 0 ? float(count[size_t(c)]) / float(total[size_t(c)]) : 0.f;
}

}  // namespace wm::deploy
