#pragma once
// Shared setup of the training-stage tests (test_stage1, test_stage2): a per-executable scratch directory
// and the tiny simulated dataset, collected with configs/collect/tiny.json and labeled with
// configs/label/tiny.json once. The raw file is then moved away: training must not need it (it holds the
// simulator's ground truth; the feature file holds none). ctest runs every test in its own process, so
// the fixture is kept on disk and reused while it is newer than the test executable.
#include <gtest/gtest.h>

#include <atomic>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <string>
#include <vector>

#include "cli_util.h"
#include "core/safetensors.h"
#include "data/labeler.h"
#include "train/collect.h"

namespace wm::testing {

// <tmp>/<name>, created once.
inline std::filesystem::path scratch_dir(const std::string& name) {
  const std::filesystem::path p = std::filesystem::temp_directory_path() / name;
  std::filesystem::create_directories(p);
  return p;
}

// Whether `stamp` was written after this test executable was built.
inline bool fresh_stamp(const std::filesystem::path& stamp) {
  return std::filesystem::exists(stamp) &&
         std::filesystem::last_write_time(stamp) > std::filesystem::last_write_time("/proc/self/exe");
}

// Collects configs/collect/tiny.json into a new raw dataset at `path`.
inline void collect_tiny_raw(const std::string& path) {
  const train::CollectConfig cfg =
      train::load_collect_config(std::string(WMVS_SOURCE_DIR) + "/configs/collect/tiny.json");
  data::DatasetInfo info;
  info.source = "simulator";
  info.config_json = cfg.json;
  info.planned = cfg.trajectories;
  info.frame_rate = cfg.frame_rate;
  info.jpeg_quality = cfg.jpeg_quality;
  info.split = data::make_split(cfg.trajectories, cfg.split_seed);
  auto w = data::RawDatasetWriter::create(path, info);
  std::atomic<bool> stop{false};
  train::collect(cfg, *w, stop, {});
  w->close();
}

// The tiny raw dataset in <dir>/raw_fixture/raw.h5 (for trainers that read the raw file: VSNet-E2H).
inline std::string tiny_raw_file(const std::filesystem::path& dir) {
  namespace fs = std::filesystem;
  const fs::path fixture = dir / "raw_fixture", stamp = fixture / "complete";
  const std::string raw = (fixture / "raw.h5").string();
  if (fresh_stamp(stamp)) return raw;
  fs::remove_all(fixture);
  fs::create_directories(fixture);
  collect_tiny_raw(raw);
  std::ofstream(stamp) << "ok\n";
  return raw;
}

// The tiny feature file in <dir>/fixture/features.h5.
inline std::string tiny_feature_file(const std::filesystem::path& dir) {
  namespace fs = std::filesystem;
  const std::string source = WMVS_SOURCE_DIR;
  const fs::path fixture = dir / "fixture", stamp = fixture / "complete";
  const std::string raw = (fixture / "raw.h5").string(), out = (fixture / "features.h5").string();
  if (fresh_stamp(stamp)) return out;
  fs::remove_all(fixture);
  fs::create_directories(fixture);
  collect_tiny_raw(raw);
  std::atomic<bool> stop{false};
  EXPECT_TRUE(data::label_dataset(data::load_label_config(source + "/configs/label/tiny.json"), raw, out,
                                  false, stop, {}));
  fs::rename(raw, fixture / "raw_moved_away.h5");
  std::ofstream(stamp) << "ok\n";
  return out;
}

// Every tensor of two safetensors files is bit-identical, in the same order under the same names.
inline void expect_same_tensors(const std::string& a, const std::string& b) {
  const auto x = load_safetensors(a).tensors, y = load_safetensors(b).tensors;
  ASSERT_EQ(x.size(), y.size());
  for (size_t i = 0; i < x.size(); ++i) {
    ASSERT_EQ(x[i].name, y[i].name);
    const Tensor p = x[i].tensor.contiguous(), q = y[i].tensor.contiguous();
    ASSERT_EQ(p.shape(), q.shape()) << x[i].name;
    ASSERT_EQ(0, std::memcmp(p.raw_data(), q.raw_data(), size_t(p.numel()) * dtype_size(p.dtype())))
        << x[i].name << " differs";
  }
}

}  // namespace wm::testing
