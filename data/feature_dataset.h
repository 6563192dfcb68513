#pragma once
// The feature dataset: what `wmvs label` derives from a raw dataset, per trajectory and frame, for
// training (layout: data/README.md, format `wmvs-features`). Written trajectory by trajectory, each marked
// complete last, so an interrupted run resumes where it stopped.
#include <array>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "data/raw_dataset.h"
#include "deploy/perception/channel_map.h"

namespace wm::data {

struct FeatureTrajectory {
  int64_t frames = 0;
  std::vector<uint16_t> goal_input;       // (33,32,32) float16 bits: adapter input of the goal image
  std::vector<uint16_t> inputs;           // (T,33,32,32) float16 bits
  std::vector<std::array<double, 4>> e;   // (T,4) servo coordinate, current minus goal (zeros where invalid)
  std::vector<uint8_t> valid;             // (T,) m_t
  std::vector<int64_t> matches, inliers;  // (T,) of the final similarity estimate
  std::vector<uint8_t> reassociated;      // (T,) the causal prediction failed and a full association ran
  std::vector<std::array<double, 9>> warp;  // (T,3,3) goal → current map that carried the goal mask
  std::array<double, 2> goal_reference{};   // goal target centroid, px
  std::vector<uint8_t> goal_mask_png;       // the goal mask from the segmenter, PNG bytes
  // Copied from the raw dataset so training reads one file: (T,) / (T,7).
  std::vector<double> t, dt;
  std::vector<Joints> q, dq;
};

struct FeatureInfo {
  std::string raw_path, backbone, segmenter, config_json;
  int backbone_dim = 0;
  std::array<double, 4> intrinsics{};  // fx fy cx cy used for normalized image coordinates
  // Size of the camera frames the descriptor grid covers (one grid cell = frame_width/32 px); 0 in files
  // written before the attribute existed.
  int64_t frame_width = 0, frame_height = 0;
  Split split;
  int64_t planned = 0;
  deploy::ChannelMap channel_map;
  int64_t channel_map_frames = 0;  // training frames the map was fitted on
  // σ: set by finish() from the training split's valid frames; absent until then.
  bool has_sigma = false;
  std::array<double, 4> sigma{};
  int64_t sigma_frames = 0;
};

class FeatureDatasetWriter {
 public:
  // Refuses an existing path (the error names it).
  static std::unique_ptr<FeatureDatasetWriter> create(const std::string& path, const FeatureInfo& info);
  // Continues an unfinished file: drops an incomplete trajectory group.
  static std::unique_ptr<FeatureDatasetWriter> resume(const std::string& path);
  virtual ~FeatureDatasetWriter() = default;
  virtual int64_t completed() const = 0;
  virtual const FeatureInfo& info() const = 0;
  virtual void append(const FeatureTrajectory& traj) = 0;
  virtual void set_sigma(const std::array<double, 4>& sigma, int64_t frames) = 0;
  virtual void close() = 0;
};

class FeatureDatasetReader {
 public:
  static std::unique_ptr<FeatureDatasetReader> open(const std::string& path);
  virtual ~FeatureDatasetReader() = default;
  virtual const FeatureInfo& info() const = 0;
  virtual int64_t size() const = 0;  // completed trajectories
  // with_inputs = false skips the (large) adapter inputs.
  virtual FeatureTrajectory read(int64_t index, bool with_inputs = true) const = 0;
};

}  // namespace wm::data
