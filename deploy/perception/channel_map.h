#pragma once
// The frozen D → 32 channel map of the adapter input (SPEC §5): PCA of backbone descriptors, fitted once
// on frames of the TRAINING split only and stored with the features and the exported weights.
#include <cstdint>
#include <vector>

#include "deploy/perception/descriptor_grid.h"

namespace wm::deploy {

inline constexpr int kAdapterChannels = 32;                         // visual channels of the adapter input
inline constexpr int kAdapterInputChannels = kAdapterChannels + 1;  // + the target mask

struct ChannelMap {
  int dim = 0;                    // D
  std::vector<float> mean;        // (D,)
  std::vector<float> components;  // (32, D), rows orthonormal, ordered by explained variance
  std::vector<double> variance;   // (32,) variance along each component on the fitting set

  bool empty() const { return dim == 0; }
  // adapter input (33, 32, 32), channel-major: channel k < 32 is component k of each cell's descriptor,
  // channel 32 the grid mask (coverage in [0, 1]).
  void adapter_input(const DescriptorGrid& grid, const std::vector<float>& grid_mask, float* out) const;
  // The same with caller-provided scratch of `dim` floats: no allocation (the runtime's control cycle).
  void adapter_input(const DescriptorGrid& grid, const std::vector<float>& grid_mask, float* out,
                     float* scratch) const;
};

// Fits on the rows of `descriptors` (n, D) — descriptor cells gathered from training frames. Deterministic:
// a symmetric eigendecomposition of the float64 covariance, each component's sign fixed so that its
// largest-magnitude entry is positive.
ChannelMap fit_channel_map(const std::vector<float>& descriptors, int64_t n, int dim);

}  // namespace wm::deploy
