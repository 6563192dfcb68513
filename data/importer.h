#pragma once
// Imports a folder of real-robot logs (layout: data/README.md, "Import folder layout") into a raw dataset
// file, so recorded trajectories enter the same pipeline as simulated ones. Imported data has no ground
// truth group.
#include <cstdint>
#include <string>

namespace wm::data {

struct ImportOptions {
  double frame_rate = 5.0;         // Hz; dt[0] of every trajectory is 1 / frame_rate
  int jpeg_quality = 95;           // re-encoding quality of the RGB images
  std::string config_json = "{}";  // stored verbatim in the root attribute config_json
};

// Reads every trajectory subfolder of `folder` (sorted by name) and writes them to a new `out_h5`
// (refused if it exists), with a make_split(n, split_seed) split. Returns the number of trajectories.
// Throws std::runtime_error naming the offending file (and line, for joints.csv); on error the partial
// output file is removed.
int64_t import_folder(const std::string& folder, const std::string& out_h5, uint64_t split_seed,
                      const ImportOptions& options = {});

}  // namespace wm::data
