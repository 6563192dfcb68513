#include "data/feature_dataset.h"

#include <cstdio>
#include <filesystem>
#include <stdexcept>

#include "data/hdf5_util.h"

namespace wm::data {
namespace {

constexpr const char* kFormat = "wmvs-features";
constexpr int kVersion = 1;
constexpr hsize_t kInputSize = hsize_t(deploy::kAdapterInputChannels) * deploy::kCells;  // 33·32·32

using h5::guard;
using h5::open_file;
using h5::traj_name;

// IEEE binary16 as an HDF5 type (HDF5 1.10 predefines none); h5py reads it as numpy float16.
H5::FloatType half_type() {
  H5::FloatType t(H5::PredType::IEEE_F32LE);
  t.setFields(15, 10, 5, 0, 10);
  t.setOffset(0);
  t.setPrecision(16);
  t.setSize(2);
  t.setEbias(15);
  return t;
}

void write_half(H5::Group& g, const std::string& name, const std::vector<uint16_t>& bits,
                std::vector<hsize_t> dims) {
  const H5::FloatType t = half_type();
  H5::DataSpace space(int(dims.size()), dims.data());
  H5::DataSet ds = g.createDataSet(name, t, space);
  if (!bits.empty()) ds.write(bits.data(), t);
}

std::vector<uint16_t> read_half(const H5::DataSet& ds, hsize_t expect, const std::string& where) {
  const H5::DataType t = ds.getDataType();
  if (t.getClass() != H5T_FLOAT || t.getSize() != 2)
    throw std::runtime_error(where + ": expected float16 data");
  hsize_t n = 1;
  for (hsize_t d : h5::dims_of(ds)) n *= d;
  if (n != expect)
    throw std::runtime_error(where + ": has " + std::to_string(n) + " values, expected " +
                             std::to_string(expect));
  std::vector<uint16_t> out(n);
  if (n) ds.read(out.data(), half_type());
  return out;
}

H5::DataSet write_f32(H5::Group& g, const std::string& name, const std::vector<float>& v,
                      std::vector<hsize_t> dims) {
  H5::DataSpace space(int(dims.size()), dims.data());
  H5::DataSet ds = g.createDataSet(name, H5::PredType::IEEE_F32LE, space);
  if (!v.empty()) ds.write(v.data(), H5::PredType::NATIVE_FLOAT);
  return ds;
}
std::vector<float> read_f32(const H5::DataSet& ds) {
  hsize_t n = 1;
  for (hsize_t d : h5::dims_of(ds)) n *= d;
  std::vector<float> out(n);
  if (n) ds.read(out.data(), H5::PredType::NATIVE_FLOAT);
  return out;
}

template <size_t N>
std::vector<double> flatten(const std::vector<std::array<double, N>>& v) {
  std::vector<double> out;
  out.reserve(v.size() * N);
  for (const auto& a : v) out.insert(out.end(), a.begin(), a.end());
  return out;
}
template <size_t N>
std::vector<std::array<double, N>> unflatten(const std::vector<double>& v, int64_t rows,
                                             const std::string& where) {
  if (v.size() != size_t(rows) * N) throw std::runtime_error(where + ": wrong length");
  std::vector<std::array<double, N>> out(static_cast<size_t>(rows));
  for (int64_t i = 0; i < rows; ++i) std::copy_n(v.data() + size_t(i) * N, N, out[size_t(i)].begin());
  return out;
}

void write_info(H5::H5File& f, const FeatureInfo& info) {
  h5::write_attr(f, "format", kFormat);
  h5::write_attr(f, "version", int64_t(kVersion));
  h5::write_attr(f, "raw_path", info.raw_path);
  h5::write_attr(f, "backbone", info.backbone);
  h5::write_attr(f, "backbone_dim", int64_t(info.backbone_dim));
  h5::write_attr(f, "segmenter", info.segmenter);
  h5::write_attr(f, "config_json", info.config_json);
  h5::write_attr(f, "planned", info.planned);
  h5::write_attr(f, "frame_width", info.frame_width);
  h5::write_attr(f, "frame_height", info.frame_height);
  H5::Group root = f.openGroup("/");
  h5::write_f64(root, "intrinsics", info.intrinsics.data(), {4});
  H5::Group split = f.createGroup("/split");
  h5::write_attr(split, "seed", info.split.seed);
  h5::write_i64(split, "train", info.split.train);
  h5::write_i64(split, "val", info.split.val);
  h5::write_i64(split, "test", info.split.test);
  H5::Group cm = f.createGroup("/channel_map");
  h5::write_attr(cm, "fitted_on", "train");
  h5::write_attr(cm, "frames", info.channel_map_frames);
  write_f32(cm, "mean", info.channel_map.mean, {hsize_t(info.channel_map.dim)});
  write_f32(cm, "components", info.channel_map.components,
            {hsize_t(deploy::kAdapterChannels), hsize_t(info.channel_map.dim)});
  h5::write_f64(cm, "variance", info.channel_map.variance.data(),
                {hsize_t(info.channel_map.variance.size())});
  f.createGroup("/trajectories");
}

FeatureInfo read_info(const H5::H5File& f, const std::string& path) {
  if (!f.attrExists("format") || h5::read_attr_str(f, "format") != kFormat)
    throw std::runtime_error(path + ": not a feature dataset (root attribute format != \"wmvs-features\")");
  const int64_t version = h5::read_attr_i64(f, "version");
  if (version != kVersion)
    throw std::runtime_error(path + ": feature format version " + std::to_string(version) +
                             ", this build reads " + std::to_string(kVersion));
  FeatureInfo info;
  info.raw_path = h5::read_attr_str(f, "raw_path");
  info.backbone = h5::read_attr_str(f, "backbone");
  info.backbone_dim = int(h5::read_attr_i64(f, "backbone_dim"));
  info.segmenter = h5::read_attr_str(f, "segmenter");
  info.config_json = h5::read_attr_str(f, "config_json");
  info.planned = h5::read_attr_i64(f, "planned");
  if (f.attrExists("frame_width") && f.attrExists("frame_height")) {
    info.frame_width = h5::read_attr_i64(f, "frame_width");
    info.frame_height = h5::read_attr_i64(f, "frame_height");
  }
  const std::vector<double> k = h5::read_f64(f.openDataSet("/intrinsics"));
  if (k.size() != 4) throw std::runtime_error(path + ": /intrinsics must hold fx fy cx cy");
  std::copy(k.begin(), k.end(), info.intrinsics.begin());
  H5::Group split = f.openGroup("/split");
  info.split.seed = h5::read_attr_u64(split, "seed");
  info.split.train = h5::read_i64(split.openDataSet("train"));
  info.split.val = h5::read_i64(split.openDataSet("val"));
  info.split.test = h5::read_i64(split.openDataSet("test"));
  H5::Group cm = f.openGroup("/channel_map");
  info.channel_map_frames = h5::read_attr_i64(cm, "frames");
  info.channel_map.mean = read_f32(cm.openDataSet("mean"));
  info.channel_map.dim = int(info.channel_map.mean.size());
  info.channel_map.components = read_f32(cm.openDataSet("components"));
  info.channel_map.variance = h5::read_f64(cm.openDataSet("variance"));
  if (info.channel_map.dim != info.backbone_dim ||
      info.channel_map.components.size() != size_t(deploy::kAdapterChannels) * size_t(info.backbone_dim))
    throw std::runtime_error(path + ": /channel_map shapes do not match backbone_dim " +
                             std::to_string(info.backbone_dim));
  if (f.attrExists("sigma_frames")) {
    const std::vector<double> s = h5::read_f64(f.openDataSet("/sigma"));
    if (s.size() != 4) throw std::runtime_error(path + ": /sigma must hold 4 values");
    std::copy(s.begin(), s.end(), info.sigma.begin());
    info.sigma_frames = h5::read_attr_i64(f, "sigma_frames");
    info.has_sigma = true;
  }
  return info;
}

struct Scan {
  int64_t complete = 0;
  std::vector<std::string> incomplete;
};

Scan scan(const H5::H5File& f, const std::string& path) {
  Scan s;
  H5::Group tg = f.openGroup("/trajectories");
  const hsize_t n = tg.getNumObjs();
  std::vector<bool> done;
  for (hsize_t i = 0; i < n; ++i) {
    const std::string name = tg.getObjnameByIdx(i);
    H5::Group g = tg.openGroup(name);
    if (g.attrExists("complete") && h5::read_attr_i64(g, "complete") == 1) {
      const int64_t idx = std::stoll(name);
      if (idx >= int64_t(done.size())) done.resize(size_t(idx + 1), false);
      done[size_t(idx)] = true;
    } else {
      s.incomplete.push_back(name);
    }
  }
  for (size_t i = 0; i < done.size(); ++i)
    if (!done[i]) throw std::runtime_error(path + ": trajectory " + traj_name(int64_t(i)) + " is missing");
  s.complete = int64_t(done.size());
  return s;
}

class Writer final : public FeatureDatasetWriter {
 public:
  Writer(std::string path, H5::H5File file, FeatureInfo info, int64_t completed)
      : path_(std::move(path)), file_(std::move(file)), info_(std::move(info)), completed_(completed) {}
  ~Writer() override {
    try {
      close();
    } catch (...) {
    }
  }
  int64_t completed() const override { return completed_; }
  const FeatureInfo& info() const override { return info_; }

  void append(const FeatureTrajectory& r) override {
    const hsize_t T = hsize_t(r.frames);
    auto bad = [&](const std::string& what) {
      return std::invalid_argument(path_ + ": trajectory " + traj_name(completed_) + ": " + what);
    };
    if (r.inputs.size() != T * kInputSize || r.goal_input.size() != kInputSize)
      throw bad("adapter inputs have the wrong size");
    if (r.e.size() != T || r.valid.size() != T || r.matches.size() != T || r.inliers.size() != T ||
        r.reassociated.size() != T || r.warp.size() != T || r.t.size() != T || r.dt.size() != T ||
        r.q.size() != T || r.dq.size() != T)
      throw bad("per-frame arrays differ in length from frames = " + std::to_string(T));
    std::lock_guard lock(h5::mutex());
    guard(path_, [&] {
      H5::Group tg = file_.openGroup("/trajectories");
      const std::string name = traj_name(completed_);
      H5::Group g = tg.createGroup(name);
      h5::write_attr(g, "frames", int64_t(T));
      write_half(g, "goal_input", r.goal_input, {hsize_t(deploy::kAdapterInputChannels), 32, 32});
      write_half(g, "inputs", r.inputs, {T, hsize_t(deploy::kAdapterInputChannels), 32, 32});
      h5::write_f64(g, "e", flatten(r.e).data(), {T, 4});
      h5::write_bytes(g, "valid", r.valid);
      h5::write_i64(g, "matches", r.matches);
      h5::write_i64(g, "inliers", r.inliers);
      h5::write_bytes(g, "reassociated", r.reassociated);
      h5::write_f64(g, "warp", flatten(r.warp).data(), {T, 3, 3});
      h5::write_f64(g, "goal_reference", r.goal_reference.data(), {2});
      h5::write_bytes(g, "goal_mask", r.goal_mask_png);
      h5::write_f64(g, "t", r.t.data(), {T});
      h5::write_f64(g, "dt", r.dt.data(), {T});
      std::vector<double> q, dq;
      for (size_t i = 0; i < T; ++i)
        q.insert(q.end(), r.q[i].begin(), r.q[i].end()), dq.insert(dq.end(), r.dq[i].begin(), r.dq[i].end());
      h5::write_f64(g, "q", q.data(), {T, 7});
      h5::write_f64(g, "dq", dq.data(), {T, 7});
      file_.flush(H5F_SCOPE_GLOBAL);
      h5::write_attr(g, "complete", int64_t(1));  // last: a group without it is an interrupted write
      file_.flush(H5F_SCOPE_GLOBAL);
    });
    ++completed_;
  }

  void set_sigma(const std::array<double, 4>& sigma, int64_t frames) override {
    std::lock_guard lock(h5::mutex());
    guard(path_, [&] {
      H5::Group root = file_.openGroup("/");
      if (h5::exists(root, "sigma")) H5Ldelete(root.getId(), "sigma", H5P_DEFAULT);
      h5::write_f64(root, "sigma", sigma.data(), {4});
      H5::DataSet ds = root.openDataSet("sigma");
      h5::write_attr(ds, "fitted_on", "train");
      h5::write_attr(file_, "sigma_frames", frames);
      file_.flush(H5F_SCOPE_GLOBAL);
    });
    info_.sigma = sigma;
    info_.sigma_frames = frames;
    info_.has_sigma = true;
  }

  void close() override {
    if (closed_) return;
    std::lock_guard lock(h5::mutex());
    guard(path_, [&] { file_.close(); });
    closed_ = true;
  }

 private:
  std::string path_;
  H5::H5File file_;
  FeatureInfo info_;
  int64_t completed_ = 0;
  bool closed_ = false;
};

class Reader final : public FeatureDatasetReader {
 public:
  Reader(std::string path, H5::H5File file, FeatureInfo info, int64_t n)
      : path_(std::move(path)), file_(std::move(file)), info_(std::move(info)), size_(n) {}
  const FeatureInfo& info() const override { return info_; }
  int64_t size() const override { return size_; }
  FeatureTrajectory read(int64_t index, bool with_inputs) const override {
    if (index < 0 || index >= size_)
      throw std::out_of_range(path_ + ": trajectory " + std::to_string(index) + " out of range (" +
                              std::to_string(size_) + ")");
    std::lock_guard lock(h5::mutex());
    return guard(path_, [&] {
      const std::string where = path_ + ": /trajectories/" + traj_name(index);
      H5::Group g = file_.openGroup("/trajectories/" + traj_name(index));
      FeatureTrajectory r;
      r.frames = h5::read_attr_i64(g, "frames");
      const hsize_t T = hsize_t(r.frames);
      r.goal_input = read_half(g.openDataSet("goal_input"), kInputSize, where + "/goal_input");
      if (with_inputs) r.inputs = read_half(g.openDataSet("inputs"), T * kInputSize, where + "/inputs");
      r.e = unflatten<4>(h5::read_f64(g.openDataSet("e")), r.frames, where + "/e");
      r.valid = h5::read_bytes(g.openDataSet("valid"));
      r.matches = h5::read_i64(g.openDataSet("matches"));
      r.inliers = h5::read_i64(g.openDataSet("inliers"));
      r.reassociated = h5::read_bytes(g.openDataSet("reassociated"));
      r.warp = unflatten<9>(h5::read_f64(g.openDataSet("warp")), r.frames, where + "/warp");
      const std::vector<double> ref = h5::read_f64(g.openDataSet("goal_reference"));
      if (ref.size() != 2) throw std::runtime_error(where + "/goal_reference: expected 2 values");
      r.goal_reference = {ref[0], ref[1]};
      r.goal_mask_png = h5::read_bytes(g.openDataSet("goal_mask"));
      r.t = h5::read_f64(g.openDataSet("t"));
      r.dt = h5::read_f64(g.openDataSet("dt"));
      const auto q = unflatten<7>(h5::read_f64(g.openDataSet("q")), r.frames, where + "/q");
      const auto dq = unflatten<7>(h5::read_f64(g.openDataSet("dq")), r.frames, where + "/dq");
      r.q.assign(q.begin(), q.end());
      r.dq.assign(dq.begin(), dq.end());
      if (r.valid.size() != T || r.matches.size() != T || r.t.size() != T)
        throw std::runtime_error(where +
                                 ": per-frame arrays differ in length from frames = " + std::to_string(T));
      return r;
    });
  }

 private:
  std::string path_;
  H5::H5File file_;
  FeatureInfo info_;
  int64_t size_;
};

}  // namespace

std::unique_ptr<FeatureDatasetWriter> FeatureDatasetWriter::create(const std::string& path,
                                                                   const FeatureInfo& info) {
  h5::quiet();
  if (std::filesystem::exists(path))
    throw std::runtime_error(path +
                             ": already exists; labeling never overwrites (use --resume, or another path)");
  if (info.channel_map.empty() || info.channel_map.dim != info.backbone_dim)
    throw std::invalid_argument(path + ": the channel map must be fitted (dim " +
                                std::to_string(info.backbone_dim) + ") before creating the file");
  std::lock_guard lock(h5::mutex());
  return guard(path, [&]() -> std::unique_ptr<FeatureDatasetWriter> {
    H5::H5File file(path, H5F_ACC_EXCL);
    write_info(file, info);
    file.flush(H5F_SCOPE_GLOBAL);
    FeatureInfo stored = info;
    stored.has_sigma = false;
    return std::make_unique<Writer>(path, std::move(file), std::move(stored), 0);
  });
}

std::unique_ptr<FeatureDatasetWriter> FeatureDatasetWriter::resume(const std::string& path) {
  h5::quiet();
  std::lock_guard lock(h5::mutex());
  H5::H5File file = open_file(path, H5F_ACC_RDWR);
  return guard(path, [&]() -> std::unique_ptr<FeatureDatasetWriter> {
    FeatureInfo info = read_info(file, path);
    Scan s = scan(file, path);
    H5::Group tg = file.openGroup("/trajectories");
    for (const auto& name : s.incomplete) H5Ldelete(tg.getId(), name.c_str(), H5P_DEFAULT);
    if (!s.incomplete.empty()) file.flush(H5F_SCOPE_GLOBAL);
    return std::make_unique<Writer>(path, std::move(file), std::move(info), s.complete);
  });
}

std::unique_ptr<FeatureDatasetReader> FeatureDatasetReader::open(const std::string& path) {
  h5::quiet();
  std::lock_guard lock(h5::mutex());
  H5::H5File file = open_file(path, H5F_ACC_RDONLY);
  return guard(path, [&]() -> std::unique_ptr<FeatureDatasetReader> {
    FeatureInfo info = read_info(file, path);
    Scan s = scan(file, path);
    return std::make_unique<Reader>(path, std::move(file), std::move(info), s.complete);
  });
}

}  // namespace wm::data
