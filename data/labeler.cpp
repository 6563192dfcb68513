#include "data/labeler.h"

#include <omp.h>

#include <atomic>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <map>
#include <numbers>
#include <stdexcept>

#include <nlohmann/json.hpp>
#include <opencv2/core/utility.hpp>
#include <opencv2/imgcodecs.hpp>

#include "core/safetensors.h"
#include "deploy/perception/segmenter.h"

namespace wm::data {
namespace {

// ROI boxes per trajectory from a JSON file {"12": [x, y, w, h], ...}.
std::map<int64_t, cv::Rect> load_rois(const std::string& path) {
  std::ifstream in(path);
  if (!in) throw std::runtime_error(path + ": cannot open the ROI file");
  nlohmann::json j;
  try {
    in >> j;
  } catch (const std::exception& e) {
    throw std::runtime_error(path + ": not valid JSON: " + e.what());
  }
  if (!j.is_object())
    throw std::runtime_error(path + ": expected an object {\"<trajectory>\": [x, y, w, h]}");
  std::map<int64_t, cv::Rect> out;
  for (auto& [k, v] : j.items()) {
    if (!v.is_array() || v.size() != 4)
      throw std::runtime_error(path + ": ROI '" + k + "' must be [x, y, w, h]");
    out[std::stoll(k)] = cv::Rect(v[0].get<int>(), v[1].get<int>(), v[2].get<int>(), v[3].get<int>());
  }
  return out;
}

struct Worker {
  std::unique_ptr<nn::Backbone> backbone;
  std::unique_ptr<deploy::TargetTracker> tracker;
};

}  // namespace

void unwrap_quarter_turns(std::vector<std::array<double, 4>>& e, const std::vector<uint8_t>& valid) {
  if (e.size() != valid.size())
    throw std::invalid_argument("unwrap_quarter_turns: " + std::to_string(e.size()) + " labels but " +
                                std::to_string(valid.size()) + " validity flags");
  constexpr double kQuarter = std::numbers::pi / 2;
  double offset = 0;   // added to frame t's Δθ: the quarter turns taken out at every jump after t
  int64_t later = -1;  // the next valid frame after t, already corrected
  for (int64_t t = int64_t(e.size()) - 1; t >= 0; --t) {
    if (!valid[size_t(t)]) continue;
    double& theta = e[size_t(t)][3];
    if (later >= 0) {
      const double jump = (theta + offset) - e[size_t(later)][3];
      offset -= kQuarter * std::round(jump / kQuarter);
    }
    theta = std::remainder(theta + offset, 2 * std::numbers::pi);
    later = t;
  }
}

LabelConfig load_label_config(const std::string& path) {
  ConfigReader r = ConfigReader::from_file(path);
  LabelConfig c;
  {
    ConfigReader b = r.child("backbone", true);
    c.backbone = deploy::parse_backbone_config(b);
  }
  {
    ConfigReader t = r.child("tracker", true);
    c.tracker = deploy::parse_tracker_options(t);
  }
  {
    ConfigReader s = r.child("segmenter", true);
    c.segmenter = s.choice("type", {"roi", "simulator_mask"}, c.segmenter);
    if (c.segmenter == "roi") {
      c.roi_source = s.choice("roi_source", {"simulator", "file"}, c.roi_source);
      if (c.roi_source == "file") c.roi_file = s.string("roi_file");  // relative to the working directory
      c.roi_margin = int(s.integer_in("margin", 0, 200, c.roi_margin));
      c.grabcut_iterations = int(s.integer_in("grabcut_iterations", 0, 20, c.grabcut_iterations));
    }
    s.finish();
  }
  {
    ConfigReader m = r.child("channel_map", true);
    c.channel_map_trajectories = int(m.integer_in("trajectories", 1, 100000, c.channel_map_trajectories));
    c.channel_map_frames_per_trajectory =
        int(m.integer_in("frames_per_trajectory", 1, 1000, c.channel_map_frames_per_trajectory));
    m.finish();
  }
  if (r.has("camera")) {
    ConfigReader k = r.child("camera");
    c.has_intrinsics = true;
    c.intrinsics.fx = k.number_in("fx", 1.0, 1e5);
    c.intrinsics.fy = k.number_in("fy", 1.0, 1e5);
    c.intrinsics.cx = k.number("cx");
    c.intrinsics.cy = k.number("cy");
    k.finish();
  }
  c.threads = int(r.integer_in("threads", 0, 256, 0));
  c.unwrap_quarter_turns = r.boolean("unwrap_quarter_turns", c.unwrap_quarter_turns);
  r.finish();
  std::ifstream in(path);
  c.json.assign(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
  return c;
}

deploy::Intrinsics label_intrinsics(const LabelConfig& cfg, const RawDatasetReader& raw) {
  if (cfg.has_intrinsics) return cfg.intrinsics;
  deploy::Intrinsics k;
  if (raw.info().source != "simulator")
    throw std::runtime_error(
        raw.path() + ": source '" + raw.info().source +
        "' stores no camera intrinsics; give \"camera\": {fx, fy, cx, cy} in the label config");
  nlohmann::json j = nlohmann::json::parse(raw.info().config_json, nullptr, false);
  const nlohmann::json* cam = nullptr;
  if (j.is_object() && j.contains("rig") && j["rig"].contains("scene") &&
      j["rig"]["scene"].contains("camera"))
    cam = &j["rig"]["scene"]["camera"];
  auto get = [&](const char* key, double fallback) {
    return cam && cam->contains(key) && (*cam)[key].is_number() ? (*cam)[key].get<double>() : fallback;
  };
  k.fx = get("fx", k.fx), k.fy = get("fy", k.fy), k.cx = get("cx", k.cx), k.cy = get("cy", k.cy);
  return k;
}

deploy::ChannelMap fit_training_channel_map(nn::Backbone& backbone, const LabelConfig& cfg,
                                            const RawDatasetReader& raw, int64_t* frames_used) {
  const std::vector<int64_t>& train = raw.info().split.train;
  if (train.empty())
    throw std::runtime_error(raw.path() + ": the training split is empty; cannot fit the channel map");
  const int64_t n = std::min<int64_t>(cfg.channel_map_trajectories, int64_t(train.size()));
  std::vector<float> cells;
  deploy::DescriptorGrid grid;
  cv::Mat scratch;
  int64_t frames = 0;
  ReadOptions opt;  // images only: never the ground truth
  for (int64_t i = 0; i < n; ++i) {
    const int64_t traj = train[size_t(i * int64_t(train.size()) / n)];
    const TrajectoryRecord r = raw.read(traj, opt);
    const int64_t T = int64_t(r.frames.size()),
                  f = std::min<int64_t>(cfg.channel_map_frames_per_trajectory, T);
    for (int64_t k = 0; k < f; ++k) {
      deploy::describe_frame(backbone, r.frames[size_t(k * T / f)], grid, scratch);
      cells.insert(cells.end(), grid.data.begin(), grid.data.end());
      ++frames;
    }
  }
  if (frames_used) *frames_used = frames;
  return deploy::fit_channel_map(cells, int64_t(cells.size() / size_t(backbone.dim())), backbone.dim());
}

std::array<double, 4> fit_sigma(const FeatureDatasetReader& features, int64_t* frames_used) {
  std::array<double, 4> acc{0, 0, 0, 0};
  int64_t n = 0;
  for (int64_t traj : features.info().split.train) {
    if (traj >= features.size()) continue;
    const FeatureTrajectory t = features.read(traj, false);
    for (int64_t i = 0; i < t.frames; ++i) {
      if (!t.valid[size_t(i)]) continue;
      for (int k = 0; k < 4; ++k) acc[size_t(k)] += t.e[size_t(i)][size_t(k)] * t.e[size_t(i)][size_t(k)];
      ++n;
    }
  }
  if (n == 0) throw std::runtime_error("fit_sigma: no valid frame in the training split");
  std::array<double, 4> sigma;
  for (int k = 0; k < 4; ++k) sigma[size_t(k)] = std::max(1e-6, std::sqrt(acc[size_t(k)] / double(n)));
  if (frames_used) *frames_used = n;
  return sigma;
}

namespace {

std::vector<uint16_t> to_half(const std::vector<float>& v) {
  std::vector<uint16_t> out(v.size());
  for (size_t i = 0; i < v.size(); ++i) out[i] = float_to_half(v[i]);
  return out;
}

FeatureTrajectory label_trajectory(const LabelConfig& cfg, const RawDatasetReader& raw, int64_t index,
                                   Worker& w, const deploy::ChannelMap& map,
                                   const std::map<int64_t, cv::Rect>& rois) {
  ReadOptions opt;  // images, q, dq, t: never the ground truth
  const TrajectoryRecord r = raw.read(index, opt);
  // The goal region: the only place any simulator ground truth enters (see labeler.h).
  cv::Mat goal_mask;
  if (cfg.segmenter == "simulator_mask") {
    goal_mask = raw.simulator_goal_mask(index);
    if (goal_mask.empty())
      throw std::runtime_error(raw.path() + ": trajectory " + std::to_string(index) +
                               " has no simulator goal mask (segmenter simulator_mask needs simulated data)");
  } else {
    cv::Rect roi;
    if (cfg.roi_source == "file") {
      auto it = rois.find(index);
      if (it == rois.end())
        throw std::runtime_error(cfg.roi_file + ": no ROI for trajectory " + std::to_string(index));
      roi = it->second;
    } else {
      const cv::Mat sim = raw.simulator_goal_mask(index);
      if (sim.empty())
        throw std::runtime_error(
            raw.path() + ": trajectory " + std::to_string(index) +
            " has no simulator goal mask to draw the ROI from (use roi_source \"file\")");
      roi = deploy::roi_around(sim, cfg.roi_margin);
    }
    goal_mask = deploy::RoiSegmenter(cfg.grabcut_iterations).segment(r.goal_rgb, roi);
  }
  deploy::TargetTracker& tracker = *w.tracker;
  tracker.set_goal(r.goal_rgb, goal_mask);

  FeatureTrajectory out;
  const int64_t T = int64_t(r.frames.size());
  out.frames = T;
  const size_t per = size_t(deploy::kAdapterInputChannels) * size_t(deploy::kCells);
  std::vector<float> input(per), inputs(per * size_t(T));
  map.adapter_input(tracker.goal_descriptors(), tracker.goal_grid_mask(), input.data());
  out.goal_input = to_half(input);
  const cv::Point2d ref = tracker.goal_reference();
  out.goal_reference = {ref.x, ref.y};
  cv::imencode(".png", goal_mask, out.goal_mask_png);
  tracker.associate(r.initial_rgb);  // the initial image: full-frame association, then causal tracking
  for (int64_t t = 0; t < T; ++t) {
    const deploy::TrackResult& res = tracker.track(r.frames[size_t(t)]);
    map.adapter_input(tracker.current_descriptors(), res.grid_mask, inputs.data() + size_t(t) * per);
    out.e.push_back(res.e);
    out.valid.push_back(res.reliable ? 1 : 0);
    out.matches.push_back(res.similarity.matches);
    out.inliers.push_back(res.similarity.inliers);
    out.reassociated.push_back(res.reassociated ? 1 : 0);
    std::array<double, 9> h;
    for (int k = 0; k < 9; ++k) h[size_t(k)] = res.goal_to_current.val[k];
    out.warp.push_back(h);
  }
  if (cfg.unwrap_quarter_turns) unwrap_quarter_turns(out.e, out.valid);
  out.inputs = to_half(inputs);
  out.t = r.t;
  out.dt = r.dt;
  out.q = r.q;
  out.dq = r.dq;
  return out;
}

}  // namespace

bool label_dataset(const LabelConfig& cfg, const std::string& raw_path, const std::string& out_path,
                   bool resume, const std::atomic<bool>& stop,
                   const std::function<void(const LabelProgress&)>& progress) {
  auto raw = RawDatasetReader::open(raw_path);
  const deploy::Intrinsics K = label_intrinsics(cfg, *raw);
  // Worker 0's backbone also names the output and fits the channel map: a DINOv2 load is ~0.5 s.
  const int threads = std::max(1, cfg.threads > 0 ? cfg.threads : omp_get_max_threads());
  std::vector<Worker> workers(static_cast<size_t>(threads));
  for (Worker& w : workers) {
    w.backbone = deploy::make_backbone(cfg.backbone);
    w.tracker = std::make_unique<deploy::TargetTracker>(*w.backbone, K, cfg.tracker);
  }
  nn::Backbone& backbone = *workers[0].backbone;
  const std::string identity = backbone.identity();
  const std::string segmenter =
      cfg.segmenter == "roi" ? deploy::RoiSegmenter(cfg.grabcut_iterations).name() + " roi=" + cfg.roi_source
                             : std::string("simulator_mask");
  std::unique_ptr<FeatureDatasetWriter> writer;
  if (resume) {
    if (!std::filesystem::exists(out_path))
      throw std::runtime_error(out_path + ": --resume given but the file does not exist");
    writer = FeatureDatasetWriter::resume(out_path);
    if (writer->info().config_json != cfg.json || writer->info().backbone != identity)
      throw std::runtime_error(out_path +
                               ": was labeled with a different config or backbone; resume with the same");
    if (writer->info().planned != raw->size())
      throw std::runtime_error(out_path + ": was labeled from a raw file with " +
                               std::to_string(writer->info().planned) + " trajectories, " + raw_path +
                               " has " + std::to_string(raw->size()));
  } else {
    if (std::filesystem::exists(out_path))
      throw std::runtime_error(out_path +
                               ": already exists (use --resume to continue it, or choose another path)");
    FeatureInfo info;
    info.raw_path = std::filesystem::absolute(raw_path).string();
    info.backbone = identity;
    info.segmenter = segmenter;
    info.config_json = cfg.json;
    info.backbone_dim = backbone.dim();
    info.intrinsics = {K.fx, K.fy, K.cx, K.cy};
    info.split = raw->info().split;
    info.planned = raw->size();
    if (raw->size() > 0) {
      const cv::Mat goal = raw->read(0).goal_rgb;
      info.frame_width = goal.cols, info.frame_height = goal.rows;
    }
    info.channel_map = fit_training_channel_map(backbone, cfg, *raw, &info.channel_map_frames);
    writer = FeatureDatasetWriter::create(out_path, info);
  }
  const deploy::ChannelMap map = writer->info().channel_map;
  const std::map<int64_t, cv::Rect> rois = cfg.segmenter == "roi" && cfg.roi_source == "file"
                                               ? load_rois(cfg.roi_file)
                                               : std::map<int64_t, cv::Rect>{};

  // One trajectory per worker at a time; each worker runs its kernels single-threaded, which is faster
  // here than splitting every small image operation across the cores.
  const int cv_threads = cv::getNumThreads();
  cv::setNumThreads(1);
  LabelProgress p;
  p.total = raw->size();
  p.done = writer->completed();
  try {
    while (writer->completed() < raw->size() && !stop.load()) {
      const int64_t first = writer->completed();
      const int64_t batch = std::min<int64_t>(threads, raw->size() - first);
      std::vector<FeatureTrajectory> out(static_cast<size_t>(batch));
      std::vector<std::string> errors(static_cast<size_t>(batch));
#pragma omp parallel for num_threads(threads) schedule(dynamic, 1)
      for (int64_t i = 0; i < batch; ++i) {
        try {
          out[size_t(i)] =
              label_trajectory(cfg, *raw, first + i, workers[size_t(omp_get_thread_num())], map, rois);
        } catch (const std::exception& e) {
          errors[size_t(i)] = e.what();
        }
      }
      for (int64_t i = 0; i < batch; ++i) {
        if (!errors[size_t(i)].empty()) throw std::runtime_error(errors[size_t(i)]);
        writer->append(out[size_t(i)]);
        p.frames += out[size_t(i)].frames;
        p.done = writer->completed();
        if (progress) progress(p);
      }
    }
  } catch (...) {
    cv::setNumThreads(cv_threads);
    throw;
  }
  cv::setNumThreads(cv_threads);
  if (writer->completed() < raw->size()) {
    writer->close();
    return false;
  }
  writer->close();
  int64_t sigma_frames = 0;
  std::array<double, 4> sigma;
  {
    auto reader = FeatureDatasetReader::open(out_path);
    sigma = fit_sigma(*reader, &sigma_frames);
  }
  writer = FeatureDatasetWriter::resume(out_path);
  writer->set_sigma(sigma, sigma_frames);
  writer->close();
  return true;
}

}  // namespace wm::data
