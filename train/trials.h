#pragma once
// Closed-loop trials of the runtime on the simulated rig (SPEC §8, paper §IV; `wmvs trials`). Each trial
// runs the deployment runtime as wmvs-servo does (ServoLoop with the method's controller — WM-VS's
// TrackerPerception + policy, or a baseline of SPEC §9 — the rig's camera, robot and SimClock) from a
// sampled start toward a sampled goal, with the external evaluator
// (train/trial_evaluator.h) inside the loop's observer: it measures the frames by AprilTag detection only
// and can only say "stop". A trial ends when the stopping supervisor says so, at the max duration, when the
// runtime stops itself for safety (the cause is recorded), or on Ctrl-C (the interrupted trial is dropped).
// The report (report.md / report.json, per-trial JSON lines, PNG figures) follows Table II and Figs. 3–5.
#include <array>
#include <atomic>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>

#include "deploy/runtime/frozen_model.h"
#include "deploy/runtime/servo_loop.h"
#include "deploy/runtime/visual_controller.h"
#include "deploy/sim/sim_rig.h"
#include "train/closed_loop_metrics.h"
#include "train/stop_supervisor.h"
#include "train/trial_evaluator.h"
#include "train/trial_sampler.h"

namespace wm::train {

struct TrialFigures {
  int best_frames = 4;        // best-frame images (Fig. 3) for trials 0..best_frames-1
  int consistency_trial = 0;  // the trajectory of the d(ê) vs E_tag figure (Fig. 5)
};

struct TrialsConfig {
  std::string description;
  std::string out = "runs/eval/default";
  int64_t trials = 30;
  // Trials run side by side, one thread each (OpenMP inside each set to 1 thread): trials are independent,
  // so 2 workers on 2 cores halve the wall time without changing any result.
  int workers = 1;
  TrialSamplerConfig sampler;
  StopSupervisorConfig supervisor;
  double max_duration_s = 60;  // simulated seconds per trial, so a wandering policy ends
  deploy::ServoConfig servo;   // its max_duration_s is max_duration_s above
  deploy::SimRigConfig rig;    // the trial rig, scene overrides (background, distractor, target) included
  TrialFigures figures;
  nlohmann::json json;  // the config as read, stored in report.json
};

// Reads configs/eval/<name>.json strictly: unknown keys and impossible values are refused by name.
// {"description", "out", "trials", "workers", "max_duration_s", "sampler": {...}, "supervisor":
// {"stall_updates",
//  "missing_frames"}, "servo": {... as configs/deploy/sim.json, without max_duration_s / max_cycles},
//  "rig": {"robot": {...}, "scene": {...}}, "figures": {"best_frames", "consistency_trial"}}
TrialsConfig load_trials_config(const std::string& path);
TrialsConfig parse_trials_config(const std::string& text, const std::string& where);

struct TrialResult {
  TrialPair pair;
  std::string end;  // "tag_error_stalled", "corners_missing", "max_duration", a safety cause, "interrupted"
  std::string reason;  // the runtime's sentence for safety stops
  bool safety_stop = false;
  bool tag_mode = true;                       // false: a target without a tag, TCP error only
  std::vector<double> t;                      // s, simulated time of each control cycle
  std::vector<char> reliable;                 // the tracker's estimate, as the controller logged it
  std::vector<deploy::JointVector> commands;  // rad/s, CycleRecord.command of each cycle
  TrialSeries series;  // the evaluator's errors + learned_error = the controller's d(ê)
  std::vector<std::array<double, 4>> e_hat;  // the controller's ê per cycle (σ units); NaN for a baseline
  std::vector<TcpError> tcp;                 // FK ground truth per cycle
  std::optional<TrialMetrics> metrics;       // tag mode, when the trial has a valid initial frame
  std::string metrics_error;
  std::optional<TagCorners> goal_corners, initial_corners, best_corners;
  std::vector<std::optional<TagCorners>> corners;  // the evaluator's detection per cycle (evaluation only)
  int64_t best_step = -1;  // t★ (tag mode) or the minimum TCP translation error's step
  cv::Mat best_frame;      // RGB of the best step (kept only when asked)
  double wall_s = 0;
};

struct TrialHooks {
  TrialEvaluator::DetectionHook detection;  // tests: tamper with the evaluator's detections
  bool keep_best_frame = true;
};

// What one trial's controller is built from and with.
struct TrialSetup {
  cv::Mat goal_rgb;  // the goal image the controller was given; the evaluator measures the goal corners on it
  std::unique_ptr<deploy::VisualController> controller;
};

// What a trials run drives: the WM-VS runtime of one model file, or a baseline (train/baseline_methods.h).
class TrialMethod {
 public:
  virtual ~TrialMethod() = default;
  // Identifies exactly what ran, for the report: the model file's checksum, a baseline's settings.
  virtual std::string identity() const = 0;
  // Renders the goal on `rig` (the arm is left at the goal; the trial resets it to the start afterwards) and
  // builds the controller from the goal image. Worker threads call it concurrently: it must not mutate the
  // method.
  virtual TrialSetup prepare(deploy::SimRig& rig, const TrialPair& pair, const TrialsConfig& cfg) const = 0;
};

// WM-VS: the runtime of one exported model (TrackerPerception on the goal image and its target region,
// ServoController with cfg.servo.gain).
class LearnedMethod final : public TrialMethod {
 public:
  explicit LearnedMethod(const deploy::FrozenModel& model) : model_(model) {}
  std::string identity() const override;
  TrialSetup prepare(deploy::SimRig& rig, const TrialPair& pair, const TrialsConfig& cfg) const override;

 private:
  const deploy::FrozenModel& model_;
};

// The goal image every method gets for `pair`: the rig's camera at the goal joints, with the pair's screened
// sensor-noise seed (identical across methods). Leaves the arm at the goal.
cv::Mat render_trial_goal(deploy::SimRig& rig, const TrialPair& pair);

// One trial of `pair`; deterministic given (config, method, pair).
TrialResult run_trial(const TrialsConfig& cfg, const TrialMethod& method, const TrialPair& pair,
                      const std::atomic<bool>& interrupt, const TrialHooks& hooks = {});
TrialResult run_trial(const TrialsConfig& cfg, const deploy::FrozenModel& model, const TrialPair& pair,
                      const std::atomic<bool>& interrupt, const TrialHooks& hooks = {});

// Per-cycle log: one JSON object per control cycle ({"t", "e_corner" (null without corners), "e_tag",
// "translation_mm", "rotation_deg", "tcp_translation_mm", "tcp_rotation_deg", "d_hat", "e_hat" ([Δx, Δy,
// Δlog s, Δθ] in σ units, null without a learned error), "corners" (the evaluator's tag corners, px, null
// when missing), "reliable"}), then
// one line {"summary": trial_summary_json(result)}.
std::string trial_jsonl(const TrialResult& result);
nlohmann::json trial_summary_json(const TrialResult& result);

struct TrialsRun {
  std::string method, model_path, model_checksum, config_path;
  nlohmann::json method_config;  // a baseline's config as read (null for a model file)
  int64_t planned = 0;
  bool interrupted = false;
  std::vector<TrialResult> results;  // completed trials, in order
};

// Samples the pairs, runs them in order, writes trials/<k>.jsonl after each and the report at the end
// (also after an interrupt, over the completed trials). `run` names the method, model and config (its
// results are filled in). `progress(done, total, note)` after each trial.
TrialsRun run_trials(const TrialsConfig& cfg, const TrialMethod& method, TrialsRun run,
                     const std::string& out_dir, const std::atomic<bool>& interrupt,
                     const std::function<void(int64_t, int64_t, const std::string&)>& progress = {});
TrialsRun run_trials(const TrialsConfig& cfg, const deploy::FrozenModel& model, TrialsRun run,
                     const std::string& out_dir, const std::atomic<bool>& interrupt,
                     const std::function<void(int64_t, int64_t, const std::string&)>& progress = {});

// The paper's Table II rows (real robot, 30 trials) as aggregates, for the reference row set.
std::vector<std::pair<std::string, MethodAggregate>> paper_table2();

// report.md, report.json and the figures for one run into out_dir. Returns the Markdown.
std::string write_trials_report(const TrialsConfig& cfg, const TrialsRun& run, const std::string& out_dir);

// One Table II from several runs' report.json files (a row per run, in order, then the paper's rows).
std::string trials_table_markdown(const std::vector<std::string>& report_json_paths);
// aggregate_json's inverse.
MethodAggregate aggregate_from_json(const nlohmann::json& j);

}  // namespace wm::train
