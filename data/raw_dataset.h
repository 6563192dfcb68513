#pragma once
// The raw dataset: what the rig records per trajectory, in one HDF5 file (layout: data/README.md).
// Model inputs (RGB, joint states, time) and simulator ground truth live in separate groups; the ground
// truth group is marked evaluation-only and no model input may ever be built from it.
#include <array>
#include <cstdint>
#include <map>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <opencv2/core.hpp>

namespace wm::data {

using Joints = std::array<double, 7>;

// Evaluation-only ground truth of one trajectory (absent for imported real-robot logs).
struct GroundTruth {
  Joints goal_q{}, initial_q{};  // the endpoint joint configurations (analysis only, never an input)
  // Projected AprilTag corners (TL, TR, BR, BL; u0 v0 u1 v1 …) per frame; NaN where the tag is not in view.
  std::array<double, 8> goal_tag_corners{}, initial_tag_corners{};
  std::vector<std::array<double, 8>> tag_corners;
  // Tool (board) pose in the robot base frame: x y z (m), qw qx qy qz.
  std::array<double, 7> goal_tcp_pose{}, initial_tcp_pose{};
  std::vector<std::array<double, 7>> tcp_pose;
  cv::Mat goal_mask, initial_mask;    // CV_8U, 255 on the target
  std::vector<cv::Mat> masks;         // per frame
  cv::Mat goal_depth, initial_depth;  // CV_32F metres (stored as 16-bit millimetres)
};

struct TrajectoryRecord {
  cv::Mat goal_rgb, initial_rgb;  // CV_8UC3, RGB order
  std::vector<cv::Mat> frames;    // T frames, RGB
  std::vector<double> t;          // T timestamps in s from the first frame
  std::vector<double> dt;         // T intervals: dt[i] = t[i] - t[i-1], dt[0] = the nominal period
  std::vector<Joints> q, dq;      // T joint positions (rad) and velocities (rad/s)
  std::optional<GroundTruth> ground_truth;
};

struct Split {
  std::vector<int64_t> train, val, test;
  uint64_t seed = 0;
};
// Splits trajectories 0..n-1 BY TRAJECTORY: a seeded shuffle, then 70 % / 15 % / 15 % (rounded so the
// three sizes sum to n). Never puts frames of one trajectory in two partitions.
Split make_split(int64_t n, uint64_t seed, double train_fraction = 0.70, double val_fraction = 0.15);

struct DatasetInfo {
  std::string format = "wmvs-raw";
  int version = 1;
  std::string source;       // "simulator" or "import:<folder>"
  std::string config_json;  // the collection config, verbatim
  int64_t planned = 0;      // trajectories the collection set out to make
  double frame_rate = 5.0;  // Hz
  Split split;
  int jpeg_quality = 95;  // RGB images (root attr jpeg_quality); masks and depth are lossless PNG
};

// What RawDatasetReader::read decodes; skipping images makes metadata scans (summaries, loaders that
// index by length) cheap.
struct ReadOptions {
  bool images = true;               // goal_rgb, initial_rgb, frames (left empty when false)
  bool ground_truth = false;        // the evaluation-only group, when present
  bool ground_truth_images = true;  // masks and depth inside it (left empty when false)
};

// Appends trajectories to a new or resumed file. Each trajectory is written whole and the file flushed,
// then the trajectory is marked complete; an interrupted write leaves an incomplete group that the next
// open (resume) removes, so the file always holds exactly the finished trajectories.
class RawDatasetWriter {
 public:
  // Creates `path`; throws if it exists (never overwrites silently).
  static std::unique_ptr<RawDatasetWriter> create(const std::string& path, const DatasetInfo& info);
  // Opens an existing file to continue it; throws if it is not a raw dataset.
  static std::unique_ptr<RawDatasetWriter> resume(const std::string& path);
  virtual ~RawDatasetWriter() = default;
  virtual int64_t completed() const = 0;  // finished trajectories, 0..completed()-1
  virtual const DatasetInfo& info() const = 0;
  // Writes trajectory number completed(); JPEG quality for frames, PNG for masks and depth.
  virtual void append(const TrajectoryRecord& r) = 0;
  // Replaces /split (e.g. to re-split a collection that stopped short of info().planned).
  virtual void set_split(const Split& split) = 0;
  virtual void close() = 0;
};

class RawDatasetReader {
 public:
  static std::unique_ptr<RawDatasetReader> open(const std::string& path);  // throws naming the file
  virtual ~RawDatasetReader() = default;
  virtual const DatasetInfo& info() const = 0;
  // Completed trajectories. When size() < info().planned (an unfinished collection) info().split is the
  // planned split restricted to the indices < size().
  virtual int64_t size() const = 0;
  virtual TrajectoryRecord read(int64_t index, bool with_ground_truth = false) const = 0;
  virtual int64_t frame_count(int64_t index) const = 0;  // without decoding images
  virtual TrajectoryRecord read(int64_t index, const ReadOptions& options) const = 0;
  virtual bool has_ground_truth(int64_t index) const = 0;
  // The simulator's rendered target mask of the goal image, and nothing else of the ground truth: what a
  // segmenter may be handed for the goal image (SPEC §5). Empty when the trajectory has no ground truth.
  virtual cv::Mat simulator_goal_mask(int64_t index) const = 0;
  virtual const std::string& path() const = 0;
};
// A reader serializes its HDF5 calls on one library-wide mutex (the serial HDF5 build is not
// thread-safe); JPEG/PNG decoding runs outside it, so several threads may share one reader.

}  // namespace wm::data
