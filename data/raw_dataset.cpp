#include "data/raw_dataset.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <numeric>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <set>
#include <stdexcept>

#include "core/rng.h"
#include "data/hdf5_util.h"

namespace wm::data {

Split make_split(int64_t n, uint64_t seed, double train_fraction, double val_fraction) {
  if (n < 0) throw std::invalid_argument("make_split: n = " + std::to_string(n) + " is negative");
  if (!(train_fraction >= 0 && val_fraction >= 0 && train_fraction + val_fraction <= 1.0 + 1e-12))
    throw std::invalid_argument("make_split: fractions train " + std::to_string(train_fraction) + ", val " +
                                std::to_string(val_fraction) + " must be >= 0 and sum to <= 1");
  std::vector<int64_t> perm(n);
  std::iota(perm.begin(), perm.end(), int64_t(0));
  Rng rng(seed);
  for (int64_t i = n - 1; i > 0; --i) std::swap(perm[i], perm[rng.below(uint64_t(i) + 1)]);  // Fisher-Yates
  int64_t n_train = std::min<int64_t>(n, std::llround(train_fraction * double(n)));
  int64_t n_val = std::min<int64_t>(n - n_train, std::llround(val_fraction * double(n)));
  Split s;
  s.seed = seed;
  s.train.assign(perm.begin(), perm.begin() + n_train);
  s.val.assign(perm.begin() + n_train, perm.begin() + n_train + n_val);
  s.test.assign(perm.begin() + n_train + n_val, perm.end());
  // Sorted partitions read the file in order; the loader shuffles within a partition anyway.
  std::sort(s.train.begin(), s.train.end());
  std::sort(s.val.begin(), s.val.end());
  std::sort(s.test.begin(), s.test.end());
  return s;
}

namespace {

constexpr const char* kFormat = "wmvs-raw";
constexpr int kVersion = 1;
constexpr const char* kGtNote = "simulator ground truth: never a model input";

using h5::traj_name;
std::string traj_path(int64_t i) { return "/trajectories/" + traj_name(i); }

// h5::guard, plus OpenCV exceptions (image codecs) turned into std::runtime_error naming the file.
template <class F>
auto guard(const std::string& path, F&& f) -> decltype(f()) {
  try {
    return h5::guard(path, f);
  } catch (const cv::Exception& e) {
    throw std::runtime_error(path + ": OpenCV error: " + e.what());
  }
}

// ---- image codecs -------------------------------------------------------------------------------

std::vector<uint8_t> encode_rgb(const cv::Mat& rgb, int quality, const std::string& what) {
  if (rgb.empty() || rgb.type() != CV_8UC3)
    throw std::invalid_argument("RawDatasetWriter::append: " + what +
                                " must be a non-empty CV_8UC3 RGB image");
  cv::Mat bgr;
  cv::cvtColor(rgb, bgr, cv::COLOR_RGB2BGR);
  std::vector<uint8_t> buf;
  if (!cv::imencode(".jpg", bgr, buf, {cv::IMWRITE_JPEG_QUALITY, quality}))
    throw std::runtime_error("RawDatasetWriter::append: JPEG encoding of " + what + " failed");
  return buf;
}
std::vector<uint8_t> encode_png(const cv::Mat& img, const std::string& what) {
  std::vector<uint8_t> buf;
  if (!cv::imencode(".png", img, buf))
    throw std::runtime_error("RawDatasetWriter::append: PNG encoding of " + what + " failed");
  return buf;
}
std::vector<uint8_t> encode_mask(const cv::Mat& m, const std::string& what) {
  if (m.empty() || m.type() != CV_8UC1)
    throw std::invalid_argument("RawDatasetWriter::append: " + what + " must be a non-empty CV_8U mask");
  return encode_png(m, what);
}
std::vector<uint8_t> encode_depth(const cv::Mat& d, const std::string& what) {
  if (d.empty() || d.type() != CV_32FC1)
    throw std::invalid_argument("RawDatasetWriter::append: " + what +
                                " must be a non-empty CV_32F depth map");
  cv::Mat mm(d.size(), CV_16UC1);
  for (int y = 0; y < d.rows; ++y) {
    const float* src = d.ptr<float>(y);
    uint16_t* dst = mm.ptr<uint16_t>(y);
    for (int x = 0; x < d.cols; ++x) {
      float v = src[x];
      // 0 marks "no depth"; 65.535 m is far beyond the rig's working volume.
      dst[x] = (std::isfinite(v) && v > 0) ? uint16_t(std::min(65535.0, std::round(double(v) * 1000.0))) : 0;
    }
  }
  return encode_png(mm, what);
}

cv::Mat decode(const std::vector<uint8_t>& bytes, int flags, const std::string& where, const char* kind) {
  cv::Mat img;
  if (!bytes.empty()) img = cv::imdecode(bytes, flags);
  if (img.empty()) throw std::runtime_error(where + " is not a decodable " + kind + " image");
  return img;
}
cv::Mat decode_rgb(const std::vector<uint8_t>& bytes, const std::string& where) {
  cv::Mat bgr = decode(bytes, cv::IMREAD_COLOR, where, "JPEG"), rgb;
  cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
  return rgb;
}
cv::Mat decode_mask(const std::vector<uint8_t>& bytes, const std::string& where) {
  cv::Mat m = decode(bytes, cv::IMREAD_GRAYSCALE, where, "PNG");
  return m;
}
cv::Mat decode_depth(const std::vector<uint8_t>& bytes, const std::string& where) {
  cv::Mat mm = decode(bytes, cv::IMREAD_UNCHANGED, where, "16-bit PNG");
  if (mm.type() != CV_16UC1) throw std::runtime_error(where + " is not a single-channel 16-bit PNG");
  cv::Mat m;
  mm.convertTo(m, CV_32F, 1e-3);
  return m;
}

// ---- file-level metadata ------------------------------------------------------------------------

void write_split(H5::H5File& file, const Split& s) {
  if (h5::exists(file, "split")) H5Ldelete(file.getId(), "split", H5P_DEFAULT);
  H5::Group g = file.createGroup("/split");
  h5::write_attr(g, "seed", s.seed);
  h5::write_i64(g, "train", s.train);
  h5::write_i64(g, "val", s.val);
  h5::write_i64(g, "test", s.test);
}

void write_info(H5::H5File& file, const DatasetInfo& info) {
  H5::Group root = file.openGroup("/");
  h5::write_attr(root, "format", kFormat);
  h5::write_attr(root, "version", kVersion);
  h5::write_attr(root, "source", info.source);
  h5::write_attr(root, "config_json", info.config_json);
  h5::write_attr(root, "planned", info.planned);
  h5::write_attr(root, "frame_rate", info.frame_rate);
  h5::write_attr(root, "jpeg_quality", info.jpeg_quality);
  write_split(file, info.split);
  file.createGroup("/trajectories");
}

// Reads and validates the root attributes and /split (index bounds are checked later, against size).
DatasetInfo read_info(const H5::H5File& file, const std::string& path) {
  H5::Group root = file.openGroup("/");
  auto attr_err = [&](const std::string& what) { return std::runtime_error(path + ": " + what); };
  if (!root.attrExists("format"))
    throw attr_err("not a wmvs raw dataset (the root group has no 'format' attribute)");
  DatasetInfo info;
  try {
    info.format = h5::read_attr_str(root, "format");
  } catch (const std::runtime_error& e) {
    throw attr_err(std::string("not a wmvs raw dataset: ") + e.what());
  }
  if (info.format != kFormat)
    throw attr_err("format is '" + info.format + "', expected '" + kFormat + "' (not a wmvs raw dataset)");
  try {
    info.version = int(h5::read_attr_i64(root, "version"));
    if (info.version != kVersion)
      throw std::runtime_error("version " + std::to_string(info.version) +
                               " is not supported (this build reads " + std::to_string(kVersion) + ")");
    info.source = h5::read_attr_str(root, "source");
    info.config_json = h5::read_attr_str(root, "config_json");
    info.planned = h5::read_attr_i64(root, "planned");
    info.frame_rate = h5::read_attr_f64(root, "frame_rate");
    if (root.attrExists("jpeg_quality")) info.jpeg_quality = int(h5::read_attr_i64(root, "jpeg_quality"));
  } catch (const std::runtime_error& e) {
    throw attr_err(std::string("/ ") + e.what());
  }
  if (!h5::exists(file, "split")) throw attr_err("missing group /split");
  if (!h5::exists(file, "trajectories")) throw attr_err("missing group /trajectories");
  H5::Group sg = file.openGroup("/split");
  try {
    info.split.seed = h5::read_attr_u64(sg, "seed");
  } catch (const std::runtime_error& e) {
    throw attr_err(std::string("/split: ") + e.what());
  }
  for (auto [name, dst] : {std::pair{"train", &info.split.train}, std::pair{"val", &info.split.val},
                           std::pair{"test", &info.split.test}}) {
    std::string where = std::string("/split/") + name;
    if (!h5::exists(sg, name)) throw attr_err("missing dataset " + where);
    H5::DataSet ds = sg.openDataSet(name);
    auto d = h5::dims_of(ds);
    if (d.size() != 1) throw attr_err(where + " has shape " + h5::shape_str(d) + ", expected (n)");
    try {
      *dst = h5::read_i64(ds);
    } catch (const std::runtime_error& e) {
      throw attr_err(where + " " + e.what());
    }
  }
  return info;
}

// Lists /trajectories: the complete group indices (must be 0..n-1) and the incomplete group names.
struct Scan {
  int64_t complete = 0;
  std::vector<std::string> incomplete;
};
Scan scan_trajectories(const H5::H5File& file, const std::string& path) {
  H5::Group tg = file.openGroup("/trajectories");
  std::set<int64_t> done;
  Scan s;
  for (hsize_t i = 0, n = tg.getNumObjs(); i < n; ++i) {
    std::string name = tg.getObjnameByIdx(i);
    bool numeric =
        !name.empty() && std::all_of(name.begin(), name.end(), [](char c) { return c >= '0' && c <= '9'; });
    if (!numeric || tg.getObjTypeByIdx(i) != H5G_GROUP)
      throw std::runtime_error(path + ": unexpected object /trajectories/" + name +
                               " (expected numbered trajectory groups)");
    H5::Group g = tg.openGroup(name);
    bool complete = false;
    if (g.attrExists("complete")) {
      try {
        complete = h5::read_attr_i64(g, "complete") == 1;
      } catch (const std::runtime_error&) {
        complete = false;
      }
    }
    if (complete)
      done.insert(std::stoll(name));
    else
      s.incomplete.push_back(name);
  }
  s.complete = int64_t(done.size());
  int64_t expect = 0;
  for (int64_t k : done) {
    if (k != expect)
      throw std::runtime_error(path + ": trajectory groups are not numbered 0.." +
                               std::to_string(s.complete - 1) + " (" + traj_path(expect) +
                               " is missing or incomplete)");
    ++expect;
  }
  return s;
}

// ---- writer -------------------------------------------------------------------------------------

// Per-frame rows are written straight from the vectors' storage, as one (T,N) block.
static_assert(sizeof(std::array<double, 7>) == 7 * sizeof(double) &&
              sizeof(std::array<double, 8>) == 8 * sizeof(double));

void check_record(const TrajectoryRecord& r, int64_t index) {
  auto fail = [&](const std::string& m) {
    throw std::invalid_argument("RawDatasetWriter::append: trajectory " + std::to_string(index) + ": " + m);
  };
  size_t T = r.frames.size();
  if (T == 0) fail("has no frames");
  auto same = [&](size_t n, const char* what) {
    if (n != T)
      fail(std::string(what) + " has " + std::to_string(n) + " entries, frames has " + std::to_string(T));
  };
  same(r.t.size(), "t");
  same(r.dt.size(), "dt");
  same(r.q.size(), "q");
  same(r.dq.size(), "dq");
  if (r.ground_truth) {
    same(r.ground_truth->tag_corners.size(), "ground_truth.tag_corners");
    same(r.ground_truth->tcp_pose.size(), "ground_truth.tcp_pose");
    same(r.ground_truth->masks.size(), "ground_truth.masks");
  }
}

class Writer final : public RawDatasetWriter {
 public:
  Writer(std::string path, H5::H5File file, DatasetInfo info, int64_t completed)
      : path_(std::move(path)), file_(std::move(file)), info_(std::move(info)), completed_(completed) {}
  ~Writer() override {
    try {
      close();
    } catch (...) {
    }
  }
  int64_t completed() const override { return completed_; }
  const DatasetInfo& info() const override { return info_; }

  void append(const TrajectoryRecord& r) override {
    if (!open_) throw std::logic_error(path_ + ": RawDatasetWriter::append after close()");
    check_record(r, completed_);
    const size_t T = r.frames.size();
    const int q = info_.jpeg_quality;
    // Encode before touching the file, so a bad image never leaves a half-written group.
    auto goal = encode_rgb(r.goal_rgb, q, "goal_rgb"), init = encode_rgb(r.initial_rgb, q, "initial_rgb");
    std::vector<std::vector<uint8_t>> frames(T), masks;
    for (size_t i = 0; i < T; ++i)
      frames[i] = encode_rgb(r.frames[i], q, "frames[" + std::to_string(i) + "]");
    std::vector<uint8_t> goal_mask, init_mask, goal_depth, init_depth;
    if (const auto& gt = r.ground_truth) {
      goal_mask = encode_mask(gt->goal_mask, "goal_mask");
      init_mask = encode_mask(gt->initial_mask, "initial_mask");
      goal_depth = encode_depth(gt->goal_depth, "goal_depth");
      init_depth = encode_depth(gt->initial_depth, "initial_depth");
      masks.resize(T);
      for (size_t i = 0; i < T; ++i) masks[i] = encode_mask(gt->masks[i], "masks[" + std::to_string(i) + "]");
    }
    std::lock_guard lock(h5::mutex());
    const std::string name = traj_name(completed_);
    guard(path_, [&] {
      H5::Group tg = file_.openGroup("/trajectories");
      try {
        H5::Group g = tg.createGroup(name);
        h5::write_attr(g, "frames", int64_t(T));
        auto rgb_attrs = [&](H5::DataSet ds) {
          h5::write_attr(ds, "encoding", "jpeg");
          h5::write_attr(ds, "quality", q);
        };
        rgb_attrs(h5::write_bytes(g, "goal_rgb", goal));
        rgb_attrs(h5::write_bytes(g, "initial_rgb", init));
        rgb_attrs(h5::write_vlen(g, "frames", frames));
        h5::write_f64(g, "t", r.t.data(), {T});
        h5::write_f64(g, "dt", r.dt.data(), {T});
        h5::write_f64(g, "q", r.q[0].data(), {T, 7});
        h5::write_f64(g, "dq", r.dq[0].data(), {T, 7});
        if (const auto& gt = r.ground_truth) {
          H5::Group gg = g.createGroup("ground_truth");
          h5::write_attr(gg, "evaluation_only", 1);
          h5::write_attr(gg, "note", kGtNote);
          h5::write_f64(gg, "goal_q", gt->goal_q.data(), {7});
          h5::write_f64(gg, "initial_q", gt->initial_q.data(), {7});
          h5::write_f64(gg, "goal_tag_corners", gt->goal_tag_corners.data(), {8});
          h5::write_f64(gg, "initial_tag_corners", gt->initial_tag_corners.data(), {8});
          h5::write_f64(gg, "tag_corners", gt->tag_corners[0].data(), {T, 8});
          h5::write_f64(gg, "goal_tcp_pose", gt->goal_tcp_pose.data(), {7});
          h5::write_f64(gg, "initial_tcp_pose", gt->initial_tcp_pose.data(), {7});
          h5::write_f64(gg, "tcp_pose", gt->tcp_pose[0].data(), {T, 7});
          auto png = [&](H5::DataSet ds) { h5::write_attr(ds, "encoding", "png"); };
          auto depth = [&](H5::DataSet ds) {
            h5::write_attr(ds, "encoding", "png");
            h5::write_attr(ds, "unit", "mm");
            h5::write_attr(ds, "dtype", "uint16");
          };
          png(h5::write_bytes(gg, "goal_mask", goal_mask));
          png(h5::write_bytes(gg, "initial_mask", init_mask));
          png(h5::write_vlen(gg, "masks", masks));
          depth(h5::write_bytes(gg, "goal_depth", goal_depth));
          depth(h5::write_bytes(gg, "initial_depth", init_depth));
        }
        // Everything on disk first; only then the marker, so a crash before it leaves a group resume drops.
        file_.flush(H5F_SCOPE_GLOBAL);
        h5::write_attr(g, "complete", 1);
        file_.flush(H5F_SCOPE_GLOBAL);
      } catch (...) {
        // Drop the half-written group so this writer (or a later resume) can write the number again.
        if (h5::exists(tg, name)) H5Ldelete(tg.getId(), name.c_str(), H5P_DEFAULT);
        throw;
      }
    });
    ++completed_;
  }

  void set_split(const Split& split) override {
    if (!open_) throw std::logic_error(path_ + ": RawDatasetWriter::set_split after close()");
    std::lock_guard lock(h5::mutex());
    guard(path_, [&] {
      write_split(file_, split);
      file_.flush(H5F_SCOPE_GLOBAL);
    });
    info_.split = split;
  }

  void close() override {
    if (!open_) return;
    open_ = false;
    std::lock_guard lock(h5::mutex());
    guard(path_, [&] {
      file_.flush(H5F_SCOPE_GLOBAL);
      file_.close();
    });
  }

 private:
  std::string path_;
  H5::H5File file_;
  DatasetInfo info_;
  int64_t completed_ = 0;
  bool open_ = true;
};

// ---- reader -------------------------------------------------------------------------------------

class Reader final : public RawDatasetReader {
 public:
  Reader(std::string path, H5::H5File file, DatasetInfo info, int64_t size)
      : path_(std::move(path)), file_(std::move(file)), info_(std::move(info)), size_(size) {}
  ~Reader() override {
    std::lock_guard lock(h5::mutex());
    try {
      file_.close();
    } catch (...) {
    }
  }
  const DatasetInfo& info() const override { return info_; }
  int64_t size() const override { return size_; }
  const std::string& path() const override { return path_; }

  int64_t frame_count(int64_t index) const override {
    check_index(index);
    std::lock_guard lock(h5::mutex());
    return guard(path_, [&] {
      H5::Group g = file_.openGroup(traj_path(index));
      return frames_attr(g, index);
    });
  }

  bool has_ground_truth(int64_t index) const override {
    check_index(index);
    std::lock_guard lock(h5::mutex());
    return guard(path_, [&] { return h5::exists(file_.openGroup(traj_path(index)), "ground_truth"); });
  }

  cv::Mat simulator_goal_mask(int64_t index) const override {
    check_index(index);
    std::vector<uint8_t> png;
    {
      std::lock_guard lock(h5::mutex());
      png = guard(path_, [&] {
        H5::Group g = file_.openGroup(traj_path(index));
        if (!h5::exists(g, "ground_truth")) return std::vector<uint8_t>{};
        return h5::read_bytes(g.openGroup("ground_truth").openDataSet("goal_mask"));
      });
    }
    if (png.empty()) return {};
    return decode_mask(png, path_ + ": " + traj_path(index) + "/ground_truth/goal_mask");
  }

  TrajectoryRecord read(int64_t index, bool with_ground_truth) const override {
    ReadOptions o;
    o.ground_truth = with_ground_truth;
    return read(index, o);
  }

  TrajectoryRecord read(int64_t index, const ReadOptions& opt) const override {
    check_index(index);
    const std::string base = traj_path(index);
    // The encoded bytes, read under the HDF5 lock; decoding happens after it is released.
    struct Raw {
      std::vector<uint8_t> goal, init, goal_mask, init_mask, goal_depth, init_depth;
      std::vector<std::vector<uint8_t>> frames, masks;
    } raw;
    TrajectoryRecord r;
    int64_t T = 0;
    {
      std::lock_guard lock(h5::mutex());
      guard(path_, [&] {
        H5::Group g = file_.openGroup(base);
        T = frames_attr(g, index);
        const hsize_t t = hsize_t(T);
        const std::string with_T = " with T=" + std::to_string(T);
        r.t = numbers(g, base, "t", {t}, "(T)" + with_T);
        r.dt = numbers(g, base, "dt", {t}, "(T)" + with_T);
        rows(numbers(g, base, "q", {t, 7}, "(T,7)" + with_T), r.q);
        rows(numbers(g, base, "dq", {t, 7}, "(T,7)" + with_T), r.dq);
        if (opt.images) {
          raw.goal = bytes(g, base, "goal_rgb");
          raw.init = bytes(g, base, "initial_rgb");
          raw.frames = vlen(g, base, "frames", t, "(T)" + with_T);
        }
        if (opt.ground_truth && h5::exists(g, "ground_truth")) {
          const std::string gb = base + "/ground_truth";
          H5::Group gg = g.openGroup("ground_truth");
          GroundTruth gt;
          fixed(numbers(gg, gb, "goal_q", {7}, "(7)"), gt.goal_q);
          fixed(numbers(gg, gb, "initial_q", {7}, "(7)"), gt.initial_q);
          fixed(numbers(gg, gb, "goal_tag_corners", {8}, "(8)"), gt.goal_tag_corners);
          fixed(numbers(gg, gb, "initial_tag_corners", {8}, "(8)"), gt.initial_tag_corners);
          rows(numbers(gg, gb, "tag_corners", {t, 8}, "(T,8)" + with_T), gt.tag_corners);
          fixed(numbers(gg, gb, "goal_tcp_pose", {7}, "(7)"), gt.goal_tcp_pose);
          fixed(numbers(gg, gb, "initial_tcp_pose", {7}, "(7)"), gt.initial_tcp_pose);
          rows(numbers(gg, gb, "tcp_pose", {t, 7}, "(T,7)" + with_T), gt.tcp_pose);
          if (opt.ground_truth_images) {
            raw.goal_mask = bytes(gg, gb, "goal_mask");
            raw.init_mask = bytes(gg, gb, "initial_mask");
            raw.masks = vlen(gg, gb, "masks", t, "(T)" + with_T);
            raw.goal_depth = bytes(gg, gb, "goal_depth");
            raw.init_depth = bytes(gg, gb, "initial_depth");
          }
          r.ground_truth = std::move(gt);
        }
      });
    }
    auto where = [&](const std::string& rel) { return path_ + ": " + base + "/" + rel; };
    guard(path_, [&] {
      if (opt.images) {
        r.goal_rgb = decode_rgb(raw.goal, where("goal_rgb"));
        r.initial_rgb = decode_rgb(raw.init, where("initial_rgb"));
        r.frames.resize(size_t(T));
        for (int64_t i = 0; i < T; ++i)
          r.frames[i] = decode_rgb(raw.frames[i], where("frames[" + std::to_string(i) + "]"));
      }
      if (r.ground_truth && opt.ground_truth_images) {
        GroundTruth& gt = *r.ground_truth;
        gt.goal_mask = decode_mask(raw.goal_mask, where("ground_truth/goal_mask"));
        gt.initial_mask = decode_mask(raw.init_mask, where("ground_truth/initial_mask"));
        gt.masks.resize(size_t(T));
        for (int64_t i = 0; i < T; ++i)
          gt.masks[i] = decode_mask(raw.masks[i], where("ground_truth/masks[" + std::to_string(i) + "]"));
        gt.goal_depth = decode_depth(raw.goal_depth, where("ground_truth/goal_depth"));
        gt.initial_depth = decode_depth(raw.init_depth, where("ground_truth/initial_depth"));
      }
    });
    return r;
  }

 private:
  void check_index(int64_t index) const {
    if (index < 0 || index >= size_)
      throw std::out_of_range(path_ + ": trajectory " + std::to_string(index) + " out of range (size " +
                              std::to_string(size_) + ")");
  }
  std::runtime_error err(const std::string& m) const { return std::runtime_error(path_ + ": " + m); }

  int64_t frames_attr(const H5::Group& g, int64_t index) const {
    try {
      int64_t T = h5::read_attr_i64(g, "frames");
      if (T < 0) throw std::runtime_error("attribute 'frames' is negative");
      return T;
    } catch (const std::runtime_error& e) {
      throw err(traj_path(index) + ": " + e.what());
    }
  }
  H5::DataSet open_ds(const H5::Group& g, const std::string& base, const std::string& name) const {
    if (!h5::exists(g, name)) throw err("missing dataset " + base + "/" + name);
    return g.openDataSet(name);
  }
  std::vector<double> numbers(const H5::Group& g, const std::string& base, const std::string& name,
                              const std::vector<hsize_t>& expect, const std::string& expect_str) const {
    H5::DataSet ds = open_ds(g, base, name);
    auto d = h5::dims_of(ds);
    if (d != expect)
      throw err(base + "/" + name + " has shape " + h5::shape_str(d) + ", expected " + expect_str);
    try {
      return h5::read_f64(ds);
    } catch (const std::runtime_error& e) {
      throw err(base + "/" + name + " " + e.what());
    }
  }
  std::vector<uint8_t> bytes(const H5::Group& g, const std::string& base, const std::string& name) const {
    H5::DataSet ds = open_ds(g, base, name);
    auto d = h5::dims_of(ds);
    if (d.size() != 1)
      throw err(base + "/" + name + " has shape " + h5::shape_str(d) + ", expected (n) bytes");
    try {
      return h5::read_bytes(ds);
    } catch (const std::runtime_error& e) {
      throw err(base + "/" + name + " " + e.what());
    }
  }
  std::vector<std::vector<uint8_t>> vlen(const H5::Group& g, const std::string& base, const std::string& name,
                                         hsize_t T, const std::string& expect_str) const {
    H5::DataSet ds = open_ds(g, base, name);
    auto d = h5::dims_of(ds);
    if (d != std::vector<hsize_t>{T})
      throw err(base + "/" + name + " has shape " + h5::shape_str(d) + ", expected " + expect_str);
    try {
      return h5::read_vlen(ds);
    } catch (const std::runtime_error& e) {
      throw err(base + "/" + name + " " + e.what());
    }
  }
  template <size_t N>
  static void rows(const std::vector<double>& v, std::vector<std::array<double, N>>& out) {
    out.resize(v.size() / N);
    for (size_t i = 0; i < out.size(); ++i) std::copy_n(v.data() + i * N, N, out[i].data());
  }
  template <size_t N>
  static void fixed(const std::vector<double>& v, std::array<double, N>& out) {
    std::copy_n(v.data(), N, out.data());
  }

  std::string path_;
  mutable H5::H5File file_;
  DatasetInfo info_;
  int64_t size_ = 0;
};

// Every split index must name a trajectory of the finished collection: < size, or, while the collection
// is unfinished (size < planned, e.g. interrupted and not yet resumed), < planned; the indices of
// trajectories not written yet are then left out of the split the reader reports.
void check_split(DatasetInfo& info, int64_t size, const std::string& path) {
  const bool unfinished = size < info.planned;
  const int64_t bound = unfinished ? info.planned : size;
  std::vector<char> seen(size_t(bound), 0);
  for (auto [name, v] : {std::pair{"train", &info.split.train}, std::pair{"val", &info.split.val},
                         std::pair{"test", &info.split.test}}) {
    for (int64_t k : *v) {
      if (k < 0 || k >= bound)
        throw std::runtime_error(path + ": /split/" + name + " holds index " + std::to_string(k) +
                                 (unfinished ? ", but the collection planned " + std::to_string(bound)
                                             : ", but the file has " + std::to_string(bound)) +
                                 " trajectories");
      if (seen[size_t(k)]++)
        throw std::runtime_error(path + ": /split/" + name + ": trajectory " + std::to_string(k) +
                                 " appears in more than one partition (or twice)");
    }
    if (unfinished)
      v->erase(std::remove_if(v->begin(), v->end(), [&](int64_t k) { return k >= size; }), v->end());
  }
}

using h5::open_file;

}  // namespace

std::unique_ptr<RawDatasetWriter> RawDatasetWriter::create(const std::string& path, const DatasetInfo& info) {
  h5::quiet();
  if (std::filesystem::exists(path))
    throw std::runtime_error(path +
                             ": already exists; RawDatasetWriter::create never overwrites (resume it, or "
                             "choose another path)");
  std::lock_guard lock(h5::mutex());
  return guard(path, [&]() -> std::unique_ptr<RawDatasetWriter> {
    // H5F_ACC_EXCL closes the race between the check above and the create.
    H5::H5File file(path, H5F_ACC_EXCL);
    DatasetInfo stored = info;
    stored.format = kFormat;
    stored.version = kVersion;
    write_info(file, stored);
    file.flush(H5F_SCOPE_GLOBAL);
    return std::make_unique<Writer>(path, std::move(file), std::move(stored), 0);
  });
}

std::unique_ptr<RawDatasetWriter> RawDatasetWriter::resume(const std::string& path) {
  h5::quiet();
  std::lock_guard lock(h5::mutex());
  H5::H5File file = open_file(path, H5F_ACC_RDWR);
  return guard(path, [&]() -> std::unique_ptr<RawDatasetWriter> {
    DatasetInfo info = read_info(file, path);
    Scan s = scan_trajectories(file, path);
    H5::Group tg = file.openGroup("/trajectories");
    for (const auto& name : s.incomplete)
      if (H5Ldelete(tg.getId(), name.c_str(), H5P_DEFAULT) < 0)
        throw std::runtime_error(path + ": cannot delete incomplete group /trajectories/" + name);
    if (!s.incomplete.empty()) file.flush(H5F_SCOPE_GLOBAL);
    return std::make_unique<Writer>(path, std::move(file), std::move(info), s.complete);
  });
}

std::unique_ptr<RawDatasetReader> RawDatasetReader::open(const std::string& path) {
  h5::quiet();
  std::lock_guard lock(h5::mutex());
  H5::H5File file = open_file(path, H5F_ACC_RDONLY);
  return guard(path, [&]() -> std::unique_ptr<RawDatasetReader> {
    DatasetInfo info = read_info(file, path);
    Scan s = scan_trajectories(file, path);  // incomplete groups (an interrupted, unresumed run) are ignored
    check_split(info, s.complete, path);
    return std::make_unique<Reader>(path, std::move(file), std::move(info), s.complete);
  });
}

}  // namespace wm::data
