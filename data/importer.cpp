#include "data/importer.h"

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <stdexcept>
#include <vector>

#include "data/raw_dataset.h"

namespace wm::data {
namespace {

namespace fs = std::filesystem;

std::string trim(const std::string& s) {
  size_t b = s.find_first_not_of(" \t\r\n"), e = s.find_last_not_of(" \t\r\n");
  return b == std::string::npos ? std::string() : s.substr(b, e - b + 1);
}

std::vector<std::string> split_csv(const std::string& line) {
  std::vector<std::string> cells;
  size_t start = 0;
  while (true) {
    size_t comma = line.find(',', start);
    cells.push_back(trim(line.substr(start, comma == std::string::npos ? std::string::npos : comma - start)));
    if (comma == std::string::npos) break;
    start = comma + 1;
  }
  return cells;
}

const std::vector<std::string>& expected_header() {
  static const std::vector<std::string> h{"t",   "q1",  "q2",  "q3",  "q4",  "q5",  "q6", "q7",
                                          "dq1", "dq2", "dq3", "dq4", "dq5", "dq6", "dq7"};
  return h;
}

struct Joints_csv {
  std::vector<double> t;
  std::vector<Joints> q, dq;
};

// joints.csv: header t,q1..q7,dq1..dq7, then one row per frame (s, rad, rad/s).
Joints_csv read_joints(const fs::path& file) {
  std::ifstream in(file);
  if (!in) throw std::runtime_error(file.string() + ": missing or unreadable file");
  const std::string f = file.string();
  std::string line;
  int64_t lineno = 0;
  while (std::getline(in, line)) {
    ++lineno;
    if (!trim(line).empty()) break;
  }
  if (trim(line).empty())
    throw std::runtime_error(f + ": empty file (expected the header t,q1,...,q7,dq1,...,dq7)");
  if (split_csv(line) != expected_header())
    throw std::runtime_error(f + ":" + std::to_string(lineno) + ": header is '" + trim(line) +
                             "', expected 't,q1,...,q7,dq1,...,dq7'");
  Joints_csv out;
  while (std::getline(in, line)) {
    ++lineno;
    if (trim(line).empty()) continue;
    const std::string at = f + ":" + std::to_string(lineno) + ": ";
    auto cells = split_csv(line);
    if (cells.size() != 15)
      throw std::runtime_error(at + "expected 15 columns (t,q1..q7,dq1..dq7), got " +
                               std::to_string(cells.size()));
    double v[15];
    for (size_t c = 0; c < 15; ++c) {
      const char* s = cells[c].c_str();
      char* end = nullptr;
      errno = 0;
      v[c] = std::strtod(s, &end);
      if (cells[c].empty() || end != s + cells[c].size() || errno == ERANGE || !std::isfinite(v[c]))
        throw std::runtime_error(at + "column " + std::to_string(c + 1) + " (" + expected_header()[c] +
                                 ") '" + cells[c] + "' is not a finite number");
    }
    if (!out.t.empty() && !(v[0] > out.t.back()))
      throw std::runtime_error(at + "t = " + cells[0] + " does not increase (previous row has " +
                               std::to_string(out.t.back()) + ")");
    out.t.push_back(v[0]);
    Joints q, dq;
    std::copy_n(v + 1, 7, q.begin());
    std::copy_n(v + 8, 7, dq.begin());
    out.q.push_back(q);
    out.dq.push_back(dq);
  }
  if (out.t.empty()) throw std::runtime_error(f + ": no data rows after the header");
  return out;
}

cv::Mat read_rgb(const fs::path& file) {
  if (!fs::is_regular_file(file)) throw std::runtime_error(file.string() + ": missing file");
  cv::Mat bgr = cv::imread(file.string(), cv::IMREAD_COLOR), rgb;
  if (bgr.empty()) throw std::runtime_error(file.string() + ": cannot decode image");
  cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
  return rgb;
}

TrajectoryRecord read_trajectory(const fs::path& dir, double frame_rate) {
  TrajectoryRecord r;
  r.goal_rgb = read_rgb(dir / "goal.png");
  r.initial_rgb = read_rgb(dir / "initial.png");
  const fs::path frames_dir = dir / "frames";
  if (!fs::is_directory(frames_dir)) throw std::runtime_error(frames_dir.string() + ": missing folder");
  std::vector<std::string> names;
  for (const auto& e : fs::directory_iterator(frames_dir))
    if (e.is_regular_file() && e.path().extension() == ".png") names.push_back(e.path().filename().string());
  std::sort(names.begin(), names.end());
  for (size_t i = 0; i < names.size(); ++i) {
    char want[32];
    std::snprintf(want, sizeof want, "%06zu.png", i);
    if (names[i] != want)
      throw std::runtime_error((frames_dir / want).string() +
                               ": missing file (frames must be numbered 000000.png, "
                               "000001.png, ... without gaps; found " +
                               names[i] + ")");
  }
  Joints_csv j = read_joints(dir / "joints.csv");
  if (names.size() != j.t.size())
    throw std::runtime_error(frames_dir.string() + ": " + std::to_string(names.size()) + " frames, but " +
                             (dir / "joints.csv").string() + " has " + std::to_string(j.t.size()) + " rows");
  for (const auto& n : names) {
    r.frames.push_back(read_rgb(frames_dir / n));
    if (r.frames.back().size() != r.frames.front().size())
      throw std::runtime_error((frames_dir / n).string() + ": size differs from " + names.front());
  }
  for (const auto& [m, name] : {std::pair{&r.goal_rgb, "goal.png"}, std::pair{&r.initial_rgb, "initial.png"}})
    if (m->size() != r.frames.front().size())
      throw std::runtime_error((dir / name).string() + ": size differs from the frames");
  // Timestamps relative to the first frame; dt[0] is the nominal period (see TrajectoryRecord).
  const double t0 = j.t.front();
  for (size_t i = 0; i < j.t.size(); ++i) {
    r.t.push_back(j.t[i] - t0);
    r.dt.push_back(i == 0 ? 1.0 / frame_rate : j.t[i] - j.t[i - 1]);
  }
  r.q = std::move(j.q);
  r.dq = std::move(j.dq);
  return r;
}

}  // namespace

int64_t import_folder(const std::string& folder, const std::string& out_h5, uint64_t split_seed,
                      const ImportOptions& options) {
  if (!(options.frame_rate > 0))
    throw std::invalid_argument("import_folder: frame_rate " + std::to_string(options.frame_rate) +
                                " must be > 0");
  if (!fs::is_directory(folder)) throw std::runtime_error(folder + ": not a folder");
  std::vector<fs::path> dirs;
  for (const auto& e : fs::directory_iterator(folder))
    if (e.is_directory()) dirs.push_back(e.path());
  std::sort(dirs.begin(), dirs.end());
  if (dirs.empty()) throw std::runtime_error(folder + ": no trajectory subfolders");

  DatasetInfo info;
  info.source = "import:" + folder;
  info.config_json = options.config_json;
  info.planned = int64_t(dirs.size());
  info.frame_rate = options.frame_rate;
  info.jpeg_quality = options.jpeg_quality;
  info.split = make_split(int64_t(dirs.size()), split_seed);
  auto writer = RawDatasetWriter::create(out_h5, info);  // throws (and touches nothing) if out_h5 exists
  try {
    for (const auto& d : dirs) writer->append(read_trajectory(d, options.frame_rate));
    writer->close();
  } catch (...) {
    // The file is ours (create refused an existing one): remove the partial import so a rerun can proceed.
    try {
      writer->close();
    } catch (...) {
    }
    writer.reset();
    std::error_code ec;
    fs::remove(out_h5, ec);
    throw;
  }
  return int64_t(dirs.size());
}

}  // namespace wm::data
