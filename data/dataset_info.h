#pragma once
// A Markdown summary of a raw dataset file (what `wmvs data info` prints).
#include <string>

#include "data/raw_dataset.h"

namespace wm::data {

// Trajectory and frame counts, split sizes, trajectory lengths (frames and seconds), and, when the file
// has simulator ground truth, the initial displacement between each trajectory's initial and goal
// endpoints (corner RMSE px, TCP translation mm and rotation deg) beside the paper's test ranges.
// Reads no images.
std::string dataset_summary(const RawDatasetReader& reader);

// The displacement measures used by the summary (exposed for tests and evaluation code).
// sqrt(mean over the 4 corners of the squared pixel distance); corners as u0 v0 u1 v1 ... u3 v3.
double corner_rmse(const std::array<double, 8>& a, const std::array<double, 8>& b);
// |translation difference| in the pose's units (m); poses are x y z qw qx qy qz.
double translation_distance(const std::array<double, 7>& a, const std::array<double, 7>& b);
// Geodesic angle between the two orientations, in radians (0..pi).
double rotation_angle(const std::array<double, 7>& a, const std::array<double, 7>& b);

}  // namespace wm::data
