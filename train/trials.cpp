#include "train/trials.h"

#include <omp.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <limits>
#include <mutex>
#include <optional>
#include <stdexcept>
#include <thread>

#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "deploy/runtime/learned_controller.h"
#include "deploy/runtime/servo_perception.h"
#include "deploy/runtime/sim_goal.h"
#include "train/plot.h"

namespace wm::train {

namespace fs = std::filesystem;
using deploy::JointVector;

namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

std::string read_text(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw std::runtime_error(path + ": cannot read");
  return std::string(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
}

std::string fmt(const char* spec, double v) {
  if (!std::isfinite(v)) return "—";
  char buf[64];
  std::snprintf(buf, sizeof buf, spec, v);
  return buf;
}

std::string mean_std_text(const MeanStd& m, const char* spec) {
  if (!m.mean) return "—";
  std::string s = fmt(spec, *m.mean);
  if (m.std) s += " ± " + fmt(spec, *m.std);
  return s;
}

nlohmann::json joints_json(const JointVector& q) { return std::vector<double>(q.begin(), q.end()); }

nlohmann::json num(double v) { return std::isfinite(v) ? nlohmann::json(v) : nlohmann::json(nullptr); }

nlohmann::json corners_json(const std::optional<TagCorners>& c) {
  if (!c) return nullptr;
  nlohmann::json a = nlohmann::json::array();
  for (const cv::Point2d& p : *c) a.push_back({p.x, p.y});
  return a;
}

// TCP errors at the first and the best step, and their reduction (paper eq. zero_shot_pose, Table III).
struct TcpSummary {
  double initial_translation_mm = kNaN, initial_rotation_deg = kNaN;
  double best_translation_mm = kNaN, best_rotation_deg = kNaN;
  double translation_reduction_pct = kNaN, rotation_reduction_pct = kNaN;
};

TcpSummary tcp_summary(const TrialResult& r) {
  TcpSummary s;
  if (r.tcp.empty() || r.best_step < 0 || r.best_step >= int64_t(r.tcp.size())) return s;
  const TcpError& a = r.tcp.front();
  const TcpError& b = r.tcp[size_t(r.best_step)];
  s.initial_translation_mm = a.translation_mm, s.initial_rotation_deg = a.rotation_deg;
  s.best_translation_mm = b.translation_mm, s.best_rotation_deg = b.rotation_deg;
  if (a.translation_mm > 0)
    s.translation_reduction_pct = percent_reduction(a.translation_mm, b.translation_mm);
  if (a.rotation_deg > 0) s.rotation_reduction_pct = percent_reduction(a.rotation_deg, b.rotation_deg);
  return s;
}

nlohmann::json tcp_json(const TcpSummary& s) {
  return {{"initial_translation_mm", num(s.initial_translation_mm)},
          {"initial_rotation_deg", num(s.initial_rotation_deg)},
          {"best_translation_mm", num(s.best_translation_mm)},
          {"best_rotation_deg", num(s.best_rotation_deg)},
          {"translation_reduction_pct", num(s.translation_reduction_pct)},
          {"rotation_reduction_pct", num(s.rotation_reduction_pct)}};
}

MeanStd mean_std_of(const std::vector<double>& v) {
  std::vector<double> finite;
  for (double x : v)
    if (std::isfinite(x)) finite.push_back(x);
  return mean_std(finite);
}

nlohmann::json mean_std_to_json(const MeanStd& m) {
  return {{"n", m.count},
          {"mean", m.mean ? nlohmann::json(*m.mean) : nlohmann::json(nullptr)},
          {"std", m.std ? nlohmann::json(*m.std) : nlohmann::json(nullptr)}};
}

MeanStd mean_std_from_json(const nlohmann::json& j) {
  MeanStd m;
  m.count = j.value("n", int64_t(0));
  if (j.contains("mean") && j["mean"].is_number()) m.mean = j["mean"].get<double>();
  if (j.contains("std") && j["std"].is_number()) m.std = j["std"].get<double>();
  return m;
}

MeanStd ms(double mean, double std) { return {30, mean, std}; }
MeanStd only_mean(double mean) { return {30, mean, std::nullopt}; }

MethodAggregate paper_row(double conv, double ret, MeanStd rmse, MeanStd trans, MeanStd rot, double non_inc,
                          double strict) {
  MethodAggregate a;
  a.trials = 30;
  a.converged = std::lround(conv * 0.3), a.retained = std::lround(ret * 0.3);
  a.convergence_pct = conv, a.retention_pct = ret;
  a.best_rmse_px = rmse, a.best_translation_mm = trans, a.best_rotation_deg = rot;
  a.non_increase_pct = only_mean(non_inc), a.strict_decrease_pct = only_mean(strict);
  return a;
}

// Frames are RGB; imwrite wants BGR.
void write_best_frame(const std::string& path, const TrialResult& r) {
  cv::Mat bgr;
  cv::cvtColor(r.best_frame, bgr, cv::COLOR_RGB2BGR);
  auto quad = [&](const std::optional<TagCorners>& c, const cv::Scalar& color, int thickness) {
    if (!c) return;
    std::vector<cv::Point> pts;
    for (const cv::Point2d& p : *c) pts.emplace_back(int(std::lround(p.x)), int(std::lround(p.y)));
    cv::polylines(bgr, pts, true, color, thickness, cv::LINE_AA);
  };
  quad(r.initial_corners, cv::Scalar(0, 0, 255), 2);  // red: initial
  quad(r.goal_corners, cv::Scalar(0, 200, 0), 2);     // green: desired
  quad(r.best_corners, cv::Scalar(0, 220, 255), 1);   // yellow: detected at the best frame
  char text[160];
  const size_t b = size_t(std::max<int64_t>(r.best_step, 0));
  if (r.tag_mode && b < r.series.corner_rmse_px.size())
    std::snprintf(text, sizeof text, "trial %lld, best step %lld: E_corner %.1f px (initial %.1f px)",
                  (long long)r.pair.index, (long long)r.best_step, r.series.corner_rmse_px[b],
                  r.series.corner_rmse_px.empty() ? kNaN : r.series.corner_rmse_px.front());
  else
    std::snprintf(text, sizeof text, "trial %lld, best step %lld: TCP %.1f mm / %.1f deg",
                  (long long)r.pair.index, (long long)r.best_step,
                  b < r.tcp.size() ? r.tcp[b].translation_mm : kNaN,
                  b < r.tcp.size() ? r.tcp[b].rotation_deg : kNaN);
  cv::putText(bgr, text, {8, 20}, cv::FONT_HERSHEY_SIMPLEX, 0.5, cv::Scalar(255, 255, 255), 2, cv::LINE_AA);
  cv::putText(bgr, text, {8, 20}, cv::FONT_HERSHEY_SIMPLEX, 0.5, cv::Scalar(0, 0, 0), 1, cv::LINE_AA);
  std::vector<uchar> png;
  if (!cv::imencode(".png", bgr, png)) throw std::runtime_error(path + ": PNG encoding failed");
  write_text_atomic(path, std::string(png.begin(), png.end()));
}

std::string range_cell(const Range& r) { return fmt("%g", r.lo) + "–" + fmt("%g", r.hi); }

}  // namespace

// ----------------------------------------------------------------------------------------------- config

TrialsConfig parse_trials_config(const std::string& text, const std::string& where) {
  ConfigReader r = ConfigReader::from_string(text, where);
  TrialsConfig c;
  c.description = r.string("description", "");
  c.out = r.string("out", c.out);
  c.trials = r.integer_in("trials", 1, 100000, c.trials);
  c.workers = int(r.integer_in("workers", 1, 64, c.workers));
  c.max_duration_s = r.number_in("max_duration_s", 0.2, 3600, c.max_duration_s);
  ConfigReader sampler = r.child("sampler");
  c.sampler = parse_trial_sampler_config(sampler);
  sampler.finish();
  ConfigReader sup = r.child("supervisor", true);
  c.supervisor.stall_updates = int(sup.integer_in("stall_updates", 1, 1000000, c.supervisor.stall_updates));
  c.supervisor.missing_frames =
      int(sup.integer_in("missing_frames", 1, 1000000, c.supervisor.missing_frames));
  sup.finish();
  ConfigReader servo = r.child("servo", true);
  for (const char* key : {"max_duration_s", "max_cycles"})
    if (servo.has(key)) servo.fail(key, "a trial's length is the top-level max_duration_s");
  c.servo = deploy::parse_servo_config(servo);
  ConfigReader rig = r.child("rig", true);
  c.rig = deploy::parse_sim_rig_config(rig);
  rig.finish();
  ConfigReader fig = r.child("figures", true);
  c.figures.best_frames = int(fig.integer_in("best_frames", 0, 1000, c.figures.best_frames));
  c.figures.consistency_trial = int(fig.integer_in(
      "consistency_trial", 0, c.trials - 1, std::min<int64_t>(c.figures.consistency_trial, c.trials - 1)));
  fig.finish();
  r.finish();
  c.json = nlohmann::json::parse(text);
  return c;
}

TrialsConfig load_trials_config(const std::string& path) {
  return parse_trials_config(read_text(path), path);
}

// ------------------------------------------------------------------------------------------------ a trial

namespace {

// The learned controller with the perception it reads through, owned together for one trial.
class OwnedLearnedController final : public deploy::VisualController {
 public:
  OwnedLearnedController(const deploy::FrozenModel& model, const deploy::GoalImage& goal,
                         const deploy::ServoConfig& servo)
      : perception_(model, goal.rgb, goal.mask),
        inner_(model, perception_, servo.gain, servo.control_period_s) {}
  const char* name() const override { return inner_.name(); }
  void start(double t) override { inner_.start(t); }
  const deploy::ControlUpdate& update(const deploy::Frame& frame, const JointVector& q, double t) override {
    return inner_.update(frame, q, t);
  }

 private:
  deploy::TrackerPerception perception_;
  deploy::LearnedController inner_;
};

}  // namespace

std::string LearnedMethod::identity() const { return model_.checksum(); }

TrialSetup LearnedMethod::prepare(deploy::SimRig& rig, const TrialPair& pair, const TrialsConfig& cfg) const {
  // The goal joints only place the arm for the goal render; the controller gets the goal image and its
  // target region, made as the model's labeler made it.
  const deploy::GoalImage goal = deploy::render_sim_goal(rig, pair.goal, model_.info(), pair.goal_seed);
  TrialSetup s;
  s.goal_rgb = goal.rgb;
  s.controller = std::make_unique<OwnedLearnedController>(model_, goal, cfg.servo);
  return s;
}

cv::Mat render_trial_goal(deploy::SimRig& rig, const TrialPair& pair) {
  rig.sim_robot().reset(pair.goal);
  return rig.render_now(pair.goal_seed).rgb;
}

TrialResult run_trial(const TrialsConfig& cfg, const deploy::FrozenModel& model, const TrialPair& pair,
                      const std::atomic<bool>& interrupt, const TrialHooks& hooks) {
  return run_trial(cfg, LearnedMethod(model), pair, interrupt, hooks);
}

TrialResult run_trial(const TrialsConfig& cfg, const TrialMethod& method, const TrialPair& pair,
                      const std::atomic<bool>& interrupt, const TrialHooks& hooks) {
  const auto t_wall = std::chrono::steady_clock::now();
  TrialResult res;
  res.pair = pair;
  const deploy::SceneConfig& sc = cfg.rig.scene;
  res.tag_mode = sc.target == "board";

  // A fresh rig per trial, so each trial is a function of its pair alone.
  deploy::SimRig rig(cfg.rig, pair.goal);
  deploy::ServoConfig servo = cfg.servo;
  servo.max_duration_s = cfg.max_duration_s;
  servo.max_cycles = 0;
  TrialSetup setup = method.prepare(rig, pair, cfg);
  TrialEvaluator evaluator(sc.intrinsics, sc.tag_size, std::nullopt, rig.kinematics(), pair.goal,
                           cfg.supervisor);
  if (res.tag_mode) {
    res.goal_corners = evaluator.detect(setup.goal_rgb);
    if (!res.goal_corners) {
      res.end = "goal_tag_not_detected";
      res.reason = "the evaluator detects no tag in the goal image";
      return res;
    }
    evaluator = TrialEvaluator(sc.intrinsics, sc.tag_size, res.goal_corners, rig.kinematics(), pair.goal,
                               cfg.supervisor);
  }
  if (hooks.detection) evaluator.set_detection_hook(hooks.detection);

  rig.sim_robot().reset(pair.start);
  rig.set_noise_seed(pair.start_seed);  // the first live frame is the screened start image
  // An RGB-D camera only for a method that asks for depth (ViT-VS-E2H); every other one gets RGB frames.
  rig.set_depth_sensor(setup.controller->needs_depth());
  deploy::ServoLoop loop(servo, *setup.controller, rig.camera(), rig.robot(), rig.clock());

  double best = std::numeric_limits<double>::infinity();
  const deploy::ServoLoop::Observer observer = [&](const deploy::Frame& frame, const deploy::CycleRecord& r) {
    // What the controller output is logged beside the measurements (d(ê) for progress consistency, the
    // commands for the isolation test); nothing of the evaluator's flows the other way.
    const int64_t step = int64_t(res.t.size());
    res.t.push_back(r.t);
    res.reliable.push_back(r.reliable ? 1 : 0);
    res.commands.push_back(r.command);
    // Progress consistency is the learned controller's d(ê); a baseline has no learned error.
    res.series.learned_error.push_back(r.update ? r.update->d_hat : kNaN);
    std::array<double, 4> e_hat{kNaN, kNaN, kNaN, kNaN};
    if (r.update) std::copy(r.update->e_hat.begin(), r.update->e_hat.end(), e_hat.begin());
    res.e_hat.push_back(e_hat);  // per component: which one holds d(ê) up near the goal
    // The simulator's true joints at this frame (ground truth for the TCP error only). The clock has not
    // moved since the frame was grabbed, so this read does not advance the simulated arm.
    const JointVector q_true = rig.sim_robot().read_state().q;
    const bool go_on = evaluator.observe(frame.rgb, q_true);
    const EvaluatedFrame& f = evaluator.frames().back();
    if (step == 0) res.initial_corners = f.corners;
    // The best step as trial_metrics defines t★ (earliest minimum of E_corner); by TCP translation for a
    // target without a tag. Only that one frame is kept.
    const double score = res.tag_mode ? f.corner_rmse_px : f.tcp.translation_mm;
    if (std::isfinite(score) && score < best) {
      best = score;
      res.best_step = step;
      res.best_corners = f.corners;
      if (hooks.keep_best_frame) frame.rgb.copyTo(res.best_frame);
    }
    return go_on;
  };
  const deploy::ServoOutcome out = loop.run(interrupt, observer);

  switch (out.cause) {
    case deploy::StopCause::kObserver:
      res.end = std::string(stop_reason_name(evaluator.supervisor().reason()));
      break;
    case deploy::StopCause::kDuration:
      res.end = "max_duration";
      break;
    case deploy::StopCause::kInterrupted:
      res.end = "interrupted";
      break;
    default:
      res.end = deploy::stop_cause_name(out.cause);
      res.safety_stop = true;
      res.reason = out.reason;
  }
  for (const EvaluatedFrame& f : evaluator.frames()) {
    res.series.corner_rmse_px.push_back(f.corner_rmse_px);
    res.series.tag_error.push_back(f.tag_error);
    res.series.translation_mm.push_back(f.translation_mm);
    res.series.rotation_deg.push_back(f.rotation_deg);
    res.corners.push_back(f.corners);
    res.tcp.push_back(f.tcp);
  }
  if (res.tag_mode) {
    try {
      res.metrics = trial_metrics(res.series);
      res.best_step = res.metrics->best_step;
    } catch (const std::exception& e) {
      res.metrics_error = e.what();
    }
  }
  res.wall_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t_wall).count();
  return res;
}

nlohmann::json trial_summary_json(const TrialResult& r) {
  return {{"index", r.pair.index},
          {"start_q", joints_json(r.pair.start)},
          {"goal_q", joints_json(r.pair.goal)},
          {"sampled",
           {{"corner_rmse_px", r.pair.corner_rmse_px},
            {"translation_mm", r.pair.translation_mm},
            {"rotation_deg", r.pair.rotation_deg},
            {"attempts", r.pair.attempts}}},
          {"end", r.end},
          {"reason", r.reason},
          {"safety_stop", r.safety_stop},
          {"tag_mode", r.tag_mode},
          {"cycles", int64_t(r.t.size())},
          {"sim_duration_s", r.t.empty() ? 0.0 : r.t.back() - r.t.front()},
          {"wall_s", r.wall_s},
          {"metrics", r.metrics ? trial_json(*r.metrics) : nlohmann::json(nullptr)},
          {"metrics_error", r.metrics_error},
          {"best_step", r.best_step},
          {"goal_corners", corners_json(r.goal_corners)},
          {"initial_corners", corners_json(r.initial_corners)},
          {"tcp", tcp_json(tcp_summary(r))}};
}

std::string trial_jsonl(const TrialResult& r) {
  std::string out;
  for (size_t k = 0; k < r.t.size(); ++k) {
    const double e = k < r.series.corner_rmse_px.size() ? r.series.corner_rmse_px[k] : kNaN;
    auto at = [&](const std::vector<double>& v) {
      return k < v.size() ? num(v[k]) : nlohmann::json(nullptr);
    };
    nlohmann::json line = {{"step", int64_t(k)},
                           {"t", r.t[k]},
                           {"e_corner", num(e)},
                           {"e_tag", at(r.series.tag_error)},
                           {"translation_mm", at(r.series.translation_mm)},
                           {"rotation_deg", at(r.series.rotation_deg)},
                           {"tcp_translation_mm", k < r.tcp.size() ? num(r.tcp[k].translation_mm) : nullptr},
                           {"tcp_rotation_deg", k < r.tcp.size() ? num(r.tcp[k].rotation_deg) : nullptr},
                           {"d_hat", at(r.series.learned_error)},
                           {"e_hat", k < r.e_hat.size() && std::isfinite(r.e_hat[k][0])
                                         ? nlohmann::json{num(r.e_hat[k][0]), num(r.e_hat[k][1]),
                                                          num(r.e_hat[k][2]), num(r.e_hat[k][3])}
                                         : nlohmann::json(nullptr)},
                           {"corners", k < r.corners.size() ? corners_json(r.corners[k]) : nullptr},
                           {"reliable", bool(r.reliable[k])}};
    out += line.dump() + "\n";
  }
  out += nlohmann::json{{"summary", trial_summary_json(r)}}.dump() + "\n";
  return out;
}

// ------------------------------------------------------------------------------------------------ a run

TrialsRun run_trials(const TrialsConfig& cfg, const deploy::FrozenModel& model, TrialsRun run,
                     const std::string& out_dir, const std::atomic<bool>& interrupt,
                     const std::function<void(int64_t, int64_t, const std::string&)>& progress) {
  return run_trials(cfg, LearnedMethod(model), std::move(run), out_dir, interrupt, progress);
}

TrialsRun run_trials(const TrialsConfig& cfg, const TrialMethod& method, TrialsRun run,
                     const std::string& out_dir, const std::atomic<bool>& interrupt,
                     const std::function<void(int64_t, int64_t, const std::string&)>& progress) {
  fs::create_directories(fs::path(out_dir) / "trials");
  run.planned = cfg.trials;
  run.model_checksum = method.identity();
  const std::vector<TrialPair> pairs = sample_trial_pairs(cfg.sampler, cfg.rig, cfg.trials);
  std::vector<std::optional<TrialResult>> done(pairs.size());
  std::atomic<size_t> next{0};
  std::atomic<bool> interrupted{false};
  std::mutex mutex;  // progress and the completed count
  int64_t completed = 0;
  auto worker = [&](bool single_thread) {
    if (single_thread) omp_set_num_threads(1);  // this thread's OpenMP team size (an ICV per thread)
    for (size_t k = next++; k < pairs.size(); k = next++) {
      const TrialPair& pair = pairs[k];
      if (interrupt.load()) {
        interrupted = true;
        return;
      }
      TrialHooks hooks;
      hooks.keep_best_frame = pair.index < cfg.figures.best_frames;
      TrialResult r;
      try {
        r = run_trial(cfg, method, pair, interrupt, hooks);
      } catch (const std::exception& e) {
        // One trial the rig cannot set up (e.g. a 3D target out of the goal image) does not end the run; it
        // is listed with its reason and has no metrics.
        r = TrialResult{};
        r.pair = pair;
        r.tag_mode = cfg.rig.scene.target == "board";
        r.end = "error";
        r.reason = e.what();
      }
      if (r.end == "interrupted") {
        interrupted = true;
        return;
      }
      write_text_atomic((fs::path(out_dir) / "trials" / (std::to_string(pair.index) + ".jsonl")).string(),
                        trial_jsonl(r));
      std::string note = "trial " + std::to_string(pair.index) + ": " + r.end;
      if (r.metrics)
        note += ", E0 " + fmt("%.0f", r.metrics->initial_rmse_px) + " px, best " +
                fmt("%.1f", r.metrics->best_rmse_px) + " px" + (r.metrics->converged ? ", converged" : "") +
                (r.metrics->retained ? ", retained" : "");
      std::lock_guard<std::mutex> lock(mutex);
      done[k] = std::move(r);
      if (progress) progress(++completed, cfg.trials, note);
    }
  };
  const int workers = int(std::min<size_t>(size_t(cfg.workers), pairs.size()));
  if (workers <= 1) {
    worker(false);
  } else {
    const int cv_threads = cv::getNumThreads();
    cv::setNumThreads(1);  // OpenCV's own pool would oversubscribe the cores the workers already fill
    std::vector<std::thread> pool;
    for (int w = 0; w < workers; ++w) pool.emplace_back(worker, true);
    for (std::thread& t : pool) t.join();
    cv::setNumThreads(cv_threads);
  }
  run.interrupted = interrupted.load();
  // The report lists the completed trials in trial order, whatever order the workers finished them in;
  // after an interrupt, only the unbroken prefix, as a sequential run would have.
  for (auto& r : done) {
    if (!r) break;
    run.results.push_back(std::move(*r));
  }
  write_trials_report(cfg, run, out_dir);
  return run;
}

// ------------------------------------------------------------------------------------------------ report

std::vector<std::pair<std::string, MethodAggregate>> paper_table2() {
  std::vector<std::pair<std::string, MethodAggregate>> rows = {
      {"paper: WM-VS (Ours)",
       paper_row(100.00, 83.33, ms(10.20, 2.30), ms(13.21, 2.32), ms(5.78, 2.55), 63.3, 34.0)},
      {"paper: WM-VS w/o Future-Error Alignment",
       paper_row(86.67, 26.67, ms(12.16, 6.51), ms(20.78, 9.51), ms(6.49, 3.82), 65.6, 26.3)},
      {"paper: WM-VS w/o Error Guidance",
       paper_row(36.67, 23.33, ms(13.51, 5.16), ms(23.06, 14.05), ms(9.09, 4.53), 40.3, 16.7)},
      {"paper: WM-VS (BC-only)",
       paper_row(90.00, 50.00, ms(11.44, 8.42), ms(12.86, 3.55), ms(6.61, 3.25), 68.8, 20.8)},
      {"paper: VSNet-E2H",
       paper_row(100.00, 0.00, ms(13.18, 2.17), ms(14.55, 4.12), ms(27.11, 4.31), 2.5, 2.0)},
      {"paper: Moment-VS",
       paper_row(66.67, 56.67, ms(20.47, 11.55), ms(25.52, 15.93), ms(18.11, 7.29), 49.3, 39.8)},
      {"paper: ViT-VS-E2H",
       paper_row(60.00, 60.00, ms(29.64, 3.12), ms(79.24, 65.40), ms(48.10, 7.96), 62.4, 33.2)},
  };
  // Progress consistency is reported for the full model only (paper §IV-F).
  rows[0].second.pearson = only_mean(0.9911);
  rows[0].second.spearman = only_mean(0.8778);
  return rows;
}

MethodAggregate aggregate_from_json(const nlohmann::json& j) {
  MethodAggregate a;
  a.trials = j.at("trials").get<int64_t>();
  a.converged = j.at("converged").get<int64_t>();
  a.retained = j.at("retained").get<int64_t>();
  if (j.at("convergence_pct").is_number()) a.convergence_pct = j["convergence_pct"].get<double>();
  if (j.at("retention_pct").is_number()) a.retention_pct = j["retention_pct"].get<double>();
  a.best_rmse_px = mean_std_from_json(j.at("best_rmse_px"));
  a.best_translation_mm = mean_std_from_json(j.at("best_translation_mm"));
  a.best_rotation_deg = mean_std_from_json(j.at("best_rotation_deg"));
  a.final_rmse_px = mean_std_from_json(j.at("final_rmse_px"));
  a.rebound = mean_std_from_json(j.at("rebound"));
  a.non_increase_pct = mean_std_from_json(j.at("non_increase_pct"));
  a.strict_decrease_pct = mean_std_from_json(j.at("strict_decrease_pct"));
  a.pearson = mean_std_from_json(j.at("pearson"));
  a.spearman = mean_std_from_json(j.at("spearman"));
  return a;
}

namespace {

std::string paper_rows_markdown() {
  std::string md;
  for (const auto& [name, agg] : paper_table2()) md += closed_loop_table_row(name, agg);
  return md;
}

const char* kTableNote =
    "Rows named `paper:` are the paper's Table II (real robot, 30 trials; rebound not reported, progress "
    "consistency for the full model only). The other rows are this simulator. Best RMSE / translation / "
    "rotation are over converged trials at the best-observed step t★ (tag PnP errors), rebound and final "
    "RMSE over retained trials, post-minimum percentages and correlations over the trials where defined; "
    "± is the sample std.\n";

}  // namespace

std::string write_trials_report(const TrialsConfig& cfg, const TrialsRun& run, const std::string& out_dir) {
  const fs::path dir(out_dir);
  fs::create_directories(dir);
  std::vector<TrialMetrics> metrics;
  std::vector<double> t0, tb, r0, rb, tred, rred;
  int64_t safety = 0, without_metrics = 0;
  for (const TrialResult& r : run.results) {
    if (r.metrics) metrics.push_back(*r.metrics);
    if (r.tag_mode && !r.metrics) ++without_metrics;
    safety += r.safety_stop;
    const TcpSummary s = tcp_summary(r);
    t0.push_back(s.initial_translation_mm), tb.push_back(s.best_translation_mm);
    r0.push_back(s.initial_rotation_deg), rb.push_back(s.best_rotation_deg);
    tred.push_back(s.translation_reduction_pct), rred.push_back(s.rotation_reduction_pct);
  }
  const MethodAggregate agg = aggregate_trials(metrics);
  const bool tag_mode = cfg.rig.scene.target == "board";

  // ---- figures
  std::vector<std::string> figures;
  {
    std::vector<Series> curves;
    for (const TrialResult& r : run.results) {
      if (!r.metrics) continue;
      Series s;
      s.name = run.results.size() <= 8 ? "trial " + std::to_string(r.pair.index) : "";
      for (int64_t k = 0; k <= r.metrics->final_valid_step; ++k)
        s.x.push_back(double(k)), s.y.push_back(r.series.corner_rmse_px[size_t(k)]);
      curves.push_back(std::move(s));
    }
    if (!curves.empty()) {
      write_line_plot((dir / "corner_rmse.png").string(), curves,
                      {run.method + ": corner RMSE through the final valid step (" +
                           std::to_string(curves.size()) + " trials)",
                       "control step", "E_corner (px)", true});
      figures.push_back("corner_rmse.png");
    }
  }
  {
    std::vector<Series> curves;
    for (const TrialResult& r : run.results) {
      Series s;
      s.name = run.results.size() <= 8 ? "trial " + std::to_string(r.pair.index) : "";
      for (size_t k = 0; k < r.tcp.size(); ++k)
        s.x.push_back(double(k)), s.y.push_back(r.tcp[k].translation_mm);
      curves.push_back(std::move(s));
    }
    if (!curves.empty()) {
      write_line_plot((dir / "tcp_translation.png").string(), curves,
                      {run.method + ": TCP translation error (forward kinematics, evaluation only)",
                       "control step", "mm", true});
      figures.push_back("tcp_translation.png");
    }
  }
  {
    const TrialResult* pick = nullptr;
    for (const TrialResult& r : run.results)
      if (r.metrics && (!pick || r.pair.index == cfg.figures.consistency_trial)) pick = &r;
    if (pick) {
      // Both signals scaled by their own maximum over the trial's valid frames, on one plot (Fig. 5).
      Series d{"learned error d(e_hat) / max", {}, {}}, e{"E_tag / max", {}, {}};
      double dmax = 0, emax = 0;
      for (size_t k = 0; k < pick->t.size(); ++k) {
        if (!std::isfinite(pick->series.tag_error[k])) continue;
        if (std::isfinite(pick->series.learned_error[k]))
          dmax = std::max(dmax, pick->series.learned_error[k]);
        emax = std::max(emax, pick->series.tag_error[k]);
      }
      for (size_t k = 0; k < pick->t.size(); ++k) {
        if (!std::isfinite(pick->series.tag_error[k])) continue;
        const double t = pick->t[k] - pick->t.front();
        d.x.push_back(t), d.y.push_back(dmax > 0 ? pick->series.learned_error[k] / dmax : kNaN);
        e.x.push_back(t), e.y.push_back(emax > 0 ? pick->series.tag_error[k] / emax : kNaN);
      }
      const std::string title =
          "trial " + std::to_string(pick->pair.index) + ": Pearson r " +
          (pick->metrics->pearson ? fmt("%.3f", *pick->metrics->pearson) : "-") + ", Spearman rho " +
          (pick->metrics->spearman ? fmt("%.3f", *pick->metrics->spearman) : "-") + " (5-frame smoothed)";
      write_line_plot((dir / "consistency.png").string(), {d, e},
                      {title, "t (s)", "normalized error", false});
      figures.push_back("consistency.png");
    }
  }
  for (const TrialResult& r : run.results) {
    if (r.best_frame.empty()) continue;
    const std::string name = "best_frame_" + std::to_string(r.pair.index) + ".png";
    write_best_frame((dir / name).string(), r);
    figures.push_back(name);
  }

  // ---- Markdown
  std::string md = "# Closed-loop trials: " + run.method + "\n\n";
  if (!cfg.description.empty()) md += cfg.description + "\n\n";
  md += "| | |\n|---|---|\n";
  md += "| config | `" + run.config_path + "` |\n";
  md += "| model | `" + run.model_path + "` (" + run.model_checksum + ") |\n";
  md += "| trials | " + std::to_string(run.results.size()) + " of " + std::to_string(run.planned) +
        (run.interrupted ? " (interrupted: partial report)" : "") + " |\n";
  md += "| scene | target " + cfg.rig.scene.target + ", background " + cfg.rig.scene.background +
        (cfg.rig.scene.distractor_enabled ? ", moving distractor" : "") + " |\n";
  if (tag_mode)
    md += "| stopping | E_tag stall " + std::to_string(cfg.supervisor.stall_updates) +
          " updates, corners missing " + std::to_string(cfg.supervisor.missing_frames) + " frames, max " +
          fmt("%g", cfg.max_duration_s) + " s simulated |\n";
  else
    md += "| stopping | max " + fmt("%g", cfg.max_duration_s) +
          " s simulated (no tag on this target: the supervisor cannot run) |\n";
  md += "| safety stops | " + std::to_string(safety) + " |\n";
  if (without_metrics)
    md += "| trials without metrics | " + std::to_string(without_metrics) + " (see the list) |\n";
  md += "\n";

  if (tag_mode) {
    md += "## Table II (transient accuracy, final retention, post-minimum behaviour)\n\n";
    md += closed_loop_table_header() + closed_loop_table_row(run.method, agg) + paper_rows_markdown() + "\n";
    md += kTableNote;
    md += "\n";
  }
  md += "## TCP error at the best frame (forward kinematics, evaluation only)\n\n";
  md += std::string("Best frame: ") +
        (tag_mode ? "the best-observed E_corner step t★."
                  : "the step with the smallest TCP translation error "
                    "(no tag on this target).") +
        " Reduction: (initial − best)/initial over all completed trials.\n\n";
  md += "| | initial | best | reduction (%) |\n|---|---|---|---|\n";
  md += "| translation (mm) | " + mean_std_text(mean_std_of(t0), "%.2f") + " | " +
        mean_std_text(mean_std_of(tb), "%.2f") + " | " + mean_std_text(mean_std_of(tred), "%.2f") + " |\n";
  md += "| rotation (deg) | " + mean_std_text(mean_std_of(r0), "%.2f") + " | " +
        mean_std_text(mean_std_of(rb), "%.2f") + " | " + mean_std_text(mean_std_of(rred), "%.2f") + " |\n\n";
  md +=
      "Paper (zero-shot, Table III): silicone finger 45.66 ± 19.46 mm / 10.34 ± 10.27° (reductions "
      "86.48 ± 5.85 / 70.01 ± 23.83 %), plastic hemisphere 31.88 ± 13.72 mm / 9.76 ± 5.89° (90.27 ± 4.34 / "
      "65.70 ± 20.03 %).\n\n";

  std::vector<double> sr, st, so;
  for (const TrialResult& r : run.results)
    sr.push_back(r.pair.corner_rmse_px), st.push_back(r.pair.translation_mm),
        so.push_back(r.pair.rotation_deg);
  auto minmax = [](const std::vector<double>& v) {
    if (v.empty()) return std::string("—");
    return fmt("%.1f", *std::min_element(v.begin(), v.end())) + "–" +
           fmt("%.1f", *std::max_element(v.begin(), v.end()));
  };
  md += "## Initial displacement of the sampled pairs\n\n";
  md += "| | sampled (min–max) | configured | paper |\n|---|---|---|---|\n";
  md += "| corner RMSE (px, detected) | " + minmax(sr) + " | " + range_cell(cfg.sampler.corner_rmse_px) +
        " | ≈ 400–500 |\n";
  md += "| TCP translation (mm) | " + minmax(st) + " | " + range_cell(cfg.sampler.translation_mm) +
        " | 300–400 |\n";
  md += "| TCP rotation (deg) | " + minmax(so) + " | " + range_cell(cfg.sampler.rotation_deg) +
        " | 19–61 |\n\n";

  md +=
      "## Trials\n\n| trial | end | cycles | E_corner(0) | best | final | conv. | ret. | best TCP (mm / deg) "
      "|\n"
      "|---|---|---|---|---|---|---|---|---|\n";
  for (const TrialResult& r : run.results) {
    const TcpSummary s = tcp_summary(r);
    md += "| " + std::to_string(r.pair.index) + " | " + r.end + (r.safety_stop ? " (safety)" : "") + " | " +
          std::to_string(r.t.size()) + " | ";
    if (r.metrics)
      md += fmt("%.1f", r.metrics->initial_rmse_px) + " | " + fmt("%.2f", r.metrics->best_rmse_px) + " | " +
            fmt("%.2f", r.metrics->final_rmse_px) + " | " + (r.metrics->converged ? "yes" : "no") + " | " +
            (r.metrics->retained ? "yes" : "no");
    else
      md += "— | — | — | — | —";
    md += " | " + fmt("%.1f", s.best_translation_mm) + " / " + fmt("%.1f", s.best_rotation_deg) + " |\n";
    if (!r.reason.empty()) md += "|  | " + r.reason + " | | | | | | | |\n";
    if (!r.metrics_error.empty()) md += "|  | metrics: " + r.metrics_error + " | | | | | | | |\n";
  }
  md += "\n## Figures\n\n";
  for (const std::string& f : figures) md += "- [" + f + "](" + f + ")\n";
  md += "\nPer-trial logs: `trials/<k>.jsonl` (one line per control cycle, then `{\"summary\": …}`).\n";

  // ---- JSON
  nlohmann::json trials = nlohmann::json::array();
  for (const TrialResult& r : run.results) trials.push_back(trial_summary_json(r));
  const nlohmann::json report = {{"method", run.method},
                                 {"model", run.model_path},
                                 {"model_checksum", run.model_checksum},
                                 {"config_path", run.config_path},
                                 {"config", cfg.json},
                                 {"method_config", run.method_config},
                                 {"planned", run.planned},
                                 {"completed", int64_t(run.results.size())},
                                 {"interrupted", run.interrupted},
                                 {"safety_stops", safety},
                                 {"aggregate", aggregate_json(agg)},
                                 {"tcp",
                                  {{"initial_translation_mm", mean_std_to_json(mean_std_of(t0))},
                                   {"best_translation_mm", mean_std_to_json(mean_std_of(tb))},
                                   {"initial_rotation_deg", mean_std_to_json(mean_std_of(r0))},
                                   {"best_rotation_deg", mean_std_to_json(mean_std_of(rb))},
                                   {"translation_reduction_pct", mean_std_to_json(mean_std_of(tred))},
                                   {"rotation_reduction_pct", mean_std_to_json(mean_std_of(rred))}}},
                                 {"figures", figures},
                                 {"trials", trials}};
  write_text_atomic((dir / "report.json").string(), report.dump(2) + "\n");
  write_text_atomic((dir / "report.md").string(), md);
  return md;
}

std::string trials_table_markdown(const std::vector<std::string>& paths) {
  std::string md = "# Closed-loop trials: Table II\n\n" + closed_loop_table_header();
  std::string sources;
  for (const std::string& p : paths) {
    nlohmann::json j;
    try {
      j = nlohmann::json::parse(read_text(p));
      const std::string method = j.at("method").get<std::string>();
      md += closed_loop_table_row(method, aggregate_from_json(j.at("aggregate")));
      sources += "- " + method + ": `" + p + "` (" + std::to_string(j.value("completed", int64_t(0))) +
                 " of " + std::to_string(j.value("planned", int64_t(0))) + " trials" +
                 (j.value("interrupted", false) ? ", interrupted" : "") + ", model " +
                 j.value("model_checksum", std::string("?")) + ")\n";
    } catch (const nlohmann::json::exception& e) {
      throw std::runtime_error(p + ": not a `wmvs trials` report.json (" + e.what() + ")");
    }
  }
  md += paper_rows_markdown() + "\n" + kTableNote + "\nRuns:\n\n" + sources;
  return md;
}

}  // namespace wm::train
