// wmvs: the project's command-line tool. Subcommands: collect, data info, data import, label, label eval,
// train, eval, eval-table, export, trials, trials-table, train-vsnet.
#include <atomic>
#include <chrono>
#include <csignal>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <map>
#include <string>
#include <vector>

#include "core/memory.h"
#include "core/progress.h"
#include "data/dataset_info.h"
#include "data/importer.h"
#include "data/label_eval.h"
#include "data/labeler.h"
#include "data/raw_dataset.h"
#include "train/baseline_methods.h"
#include "train/collect.h"
#include "train/export.h"
#include "train/plot.h"
#include "train/stage1.h"
#include "train/stage2.h"
#include "train/stage2_eval.h"
#include "train/trials.h"
#include "train/vsnet_training.h"

namespace {

std::atomic<bool> g_stop{false};
void on_signal(int) { g_stop.store(true); }

const char* kUsage =
    "usage: wmvs <command> [options]\n"
    "\n"
    "commands:\n"
    "  collect --config configs/collect/<name>.json --out <file>.h5 [--resume]\n"
    "      Collect trajectories on the simulated rig (SPEC §4). Ctrl-C stops after the current\n"
    "      trajectory and leaves a valid file; --resume continues an interrupted file.\n"
    "  data info <file>.h5\n"
    "      Trajectories, frames, split sizes, lengths and initial displacement vs the paper's ranges.\n"
    "  data import --folder <dir> --out <file>.h5 [--split-seed N]\n"
    "      Import real robot logs from the folder layout documented in data/README.md.\n"
    "  label --config configs/label/<name>.json --raw <raw>.h5 --out <features>.h5 [--resume]\n"
    "      Offline labels (SPEC §5): descriptor grids, tracked target masks, servo coordinates,\n"
    "      validity; channel map and σ fitted on the training split.\n"
    "  label eval --features <features>.h5 --raw <raw>.h5 [--split all|train|val|test] [--json F]\n"
    "      Label accuracy against the simulator's ground truth (evaluation only).\n"
    "  train --config configs/<paper|quick>/stage<1|2>.json [--features F] [--out DIR] [--resume]\n"
    "        [--world-model W]\n"
    "      Train a stage from its config (\"stage\": 1 world model, 2 policy on the frozen Stage 1\n"
    "      world model): early stopping on the validation split, checkpoints, metrics.\n"
    "  eval --config <stage config> --split test [--features F] [--out DIR] [--world-model W]\n"
    "      Evaluate the trained stage on a split: Markdown + JSON report, training curves (PNG).\n"
    "  eval-table --table out.md [--split test] [--features F] <stage 2 config>...\n"
    "      Evaluate several Stage 2 runs (the full model and its ablations) into one comparison table.\n"
    "  export --stage1 <weights> --stage2 <weights> --features <features>.h5 --out model.wmvs\n"
    "      Freeze the world model, the policy and the feature file's perception settings into the\n"
    "      one file the runtime (wmvs-servo) reads.\n"
    "  trials --config configs/eval/<name>.json (--model model.wmvs | --baseline\n"
    "         configs/baselines/<b>.json [--weights W]) [--out DIR] [--method NAME]\n"
    "      Closed-loop trials of the runtime (or a baseline of SPEC §9) on the simulated rig with the\n"
    "      external AprilTag evaluator and stopping supervisor (SPEC §8): Table II report, logs, figures.\n"
    "  trials-table --out table.md <run>/report.json...\n"
    "      Several trials runs (one per method) merged into one Table II.\n"
    "  train-vsnet --config configs/baselines/vsnet.json --raw <raw>.h5 --out DIR [--resume]\n"
    "      Train the VSNet-E2H baseline (SPEC §9) on the raw dataset's training split; weights in\n"
    "      DIR/vsnet.safetensors, test-split pose errors in DIR/report.md / report.json.\n"
    "\n"
    "Every command takes --help.\n";

// Parses "--key value" and "--flag" options; positional arguments are kept in order.
struct Args {
  std::map<std::string, std::string> opts;
  std::vector<std::string> positional;
  bool help = false;
};

Args parse(int argc, char** argv, int first, const std::vector<std::string>& flags,
           const std::vector<std::string>& valued) {
  Args a;
  for (int i = first; i < argc; ++i) {
    std::string s = argv[i];
    if (s == "--help" || s == "-h") {
      a.help = true;
    } else if (s.rfind("--", 0) == 0) {
      std::string key = s.substr(2);
      bool is_flag = std::find(flags.begin(), flags.end(), key) != flags.end();
      bool is_valued = std::find(valued.begin(), valued.end(), key) != valued.end();
      if (is_flag) {
        a.opts[key] = "1";
      } else if (is_valued) {
        if (i + 1 >= argc) throw std::invalid_argument("option --" + key + " needs a value");
        a.opts[key] = argv[++i];
      } else {
        throw std::invalid_argument("unknown option '" + s + "'");
      }
    } else {
      a.positional.push_back(s);
    }
  }
  return a;
}

std::string required(const Args& a, const std::string& key) {
  auto it = a.opts.find(key);
  if (it == a.opts.end()) throw std::invalid_argument("missing required option --" + key);
  return it->second;
}

int cmd_collect(int argc, char** argv) {
  Args a = parse(argc, argv, 2, {"resume"}, {"config", "out"});
  if (a.help) {
    std::printf(
        "usage: wmvs collect --config configs/collect/<name>.json --out <file>.h5 [--resume]\n"
        "Collects the configured number of trajectories on the simulated rig. The output file is never\n"
        "overwritten: without --resume an existing path is refused. Ctrl-C finishes the current\n"
        "trajectory, closes the file (valid, holding every finished trajectory) and exits 130.\n");
    return 0;
  }
  std::string config = required(a, "config"), out = required(a, "out");
  bool resume = a.opts.count("resume");
  wm::train::CollectConfig cfg = wm::train::load_collect_config(config);
  std::unique_ptr<wm::data::RawDatasetWriter> writer;
  if (resume) {
    if (!std::filesystem::exists(out))
      throw std::runtime_error(out + ": --resume given but the file does not exist");
    writer = wm::data::RawDatasetWriter::resume(out);
    if (writer->info().config_json != cfg.json)
      throw std::runtime_error(out + ": was collected with a different config than " + config +
                               "; resume with the same config");
  } else {
    if (std::filesystem::exists(out))
      throw std::runtime_error(out +
                               ": already exists (use --resume to continue it, or choose another path)");
    wm::data::DatasetInfo info;
    info.source = "simulator";
    info.config_json = cfg.json;
    info.planned = cfg.trajectories;
    info.frame_rate = cfg.frame_rate;
    info.jpeg_quality = cfg.jpeg_quality;
    info.split = wm::data::make_split(cfg.trajectories, cfg.split_seed);
    writer = wm::data::RawDatasetWriter::create(out, info);
  }
  std::signal(SIGINT, on_signal);
  std::signal(SIGTERM, on_signal);
  wm::Progress progress("collect", cfg.trajectories, "traj");
  wm::train::collect(cfg, *writer, g_stop, [&](int64_t done, int64_t) { progress.update(done); });
  int64_t done = writer->completed();
  writer->close();
  if (done < cfg.trajectories) {
    std::fprintf(stderr, "\ninterrupted: %s holds %lld of %lld trajectories; continue with --resume\n",
                 out.c_str(), (long long)done, (long long)cfg.trajectories);
    return 130;
  }
  progress.finish(out);
  return 0;
}

int cmd_data(int argc, char** argv) {
  if (argc < 3 || std::string(argv[2]) == "--help" || std::string(argv[2]) == "-h") {
    std::printf(
        "usage: wmvs data info <file>.h5\n"
        "       wmvs data import --folder <dir> --out <file>.h5 [--split-seed N]\n");
    return argc < 3 ? 2 : 0;
  }
  std::string sub = argv[2];
  if (sub == "info") {
    Args a = parse(argc, argv, 3, {}, {});
    if (a.help || a.positional.size() != 1) {
      std::printf("usage: wmvs data info <file>.h5\n");
      return a.help ? 0 : 2;
    }
    auto reader = wm::data::RawDatasetReader::open(a.positional[0]);
    std::printf("%s", wm::data::dataset_summary(*reader).c_str());
    return 0;
  }
  if (sub == "import") {
    Args a = parse(argc, argv, 3, {}, {"folder", "out", "split-seed"});
    if (a.help) {
      std::printf(
          "usage: wmvs data import --folder <dir> --out <file>.h5 [--split-seed N]\n"
          "Per trajectory a subfolder with goal.png, initial.png, frames/NNNNNN.png and joints.csv\n"
          "(t,q1..q7,dq1..dq7); see data/README.md.\n");
      return 0;
    }
    uint64_t seed = a.opts.count("split-seed") ? std::stoull(a.opts["split-seed"]) : 7;
    int64_t n = wm::data::import_folder(required(a, "folder"), required(a, "out"), seed);
    std::printf("imported %lld trajectories into %s\n", (long long)n, required(a, "out").c_str());
    return 0;
  }
  std::fprintf(stderr, "wmvs data: unknown subcommand '%s' (see wmvs data --help)\n", sub.c_str());
  return 2;
}

int cmd_label_eval(int argc, char** argv) {
  Args a = parse(argc, argv, 3, {}, {"features", "raw", "split", "json"});
  if (a.help) {
    std::printf(
        "usage: wmvs label eval --features <features>.h5 --raw <raw>.h5 [--split all|train|val|test] [--json "
        "F]\n"
        "Compares the labels with the simulator's ground truth: the similarity between each frame's and the\n"
        "goal's projected tag corners, read at the labels' goal reference point. Prints a Markdown table "
        "per\n"
        "split (validity on frames with the tag in view, median and p90 errors, mean per-trajectory\n"
        "Spearman ρ between d(e) and E_tag, tracking IoU against the rendered mask) with issue 4's targets;\n"
        "--json also writes them as JSON. Exit status 0 whatever the numbers.\n");
    return 0;
  }
  auto features = wm::data::FeatureDatasetReader::open(required(a, "features"));
  auto raw = wm::data::RawDatasetReader::open(required(a, "raw"));
  const std::string which = a.opts.count("split") ? a.opts["split"] : "all";
  const wm::data::Split& split = features->info().split;
  std::vector<std::pair<std::string, std::vector<int64_t>>> parts;
  if (which == "all" || which == "train") parts.emplace_back("train", split.train);
  if (which == "all" || which == "val") parts.emplace_back("val", split.val);
  if (which == "all" || which == "test") parts.emplace_back("test", split.test);
  if (parts.empty())
    throw std::invalid_argument("--split must be all, train, val or test, got '" + which + "'");
  if (which == "all") {
    std::vector<int64_t> every(size_t(features->size()));
    for (int64_t i = 0; i < features->size(); ++i) every[size_t(i)] = i;
    parts.emplace_back("all", every);
  }
  std::vector<std::pair<std::string, wm::data::LabelAccuracy>> rows;
  for (auto& [name, idx] : parts) {
    std::vector<int64_t> present;
    for (int64_t i : idx)
      if (i < features->size()) present.push_back(i);
    wm::Progress progress("eval " + name, int64_t(present.size()), "traj");
    rows.emplace_back(name, wm::data::evaluate_labels(*features, *raw, present,
                                                      [&](int64_t d, int64_t) { progress.update(d); }));
    progress.finish();
  }
  const auto& info = features->info();
  std::printf(
      "labels: %s\nbackbone: %s\nσ (train, %lld frames): Δx %.4f  Δy %.4f  Δlog s %.4f  Δθ %.4f rad\n\n%s",
      required(a, "features").c_str(), info.backbone.c_str(), (long long)info.sigma_frames, info.sigma[0],
      info.sigma[1], info.sigma[2], info.sigma[3], wm::data::label_accuracy_markdown(rows).c_str());
  if (a.opts.count("json")) {
    const std::string path = a.opts["json"], tmp = path + ".tmp";
    {
      std::ofstream out(tmp);
      out << wm::data::label_accuracy_json(rows).dump(2) << "\n";
      if (!out) throw std::runtime_error(tmp + ": cannot write");
    }
    std::filesystem::rename(tmp, path);
  }
  return 0;
}

int cmd_label(int argc, char** argv) {
  if (argc >= 3 && std::string(argv[2]) == "eval") return cmd_label_eval(argc, argv);
  Args a = parse(argc, argv, 2, {"resume"}, {"config", "raw", "out"});
  if (a.help) {
    std::printf(
        "usage: wmvs label --config configs/label/<name>.json --raw <raw>.h5 --out <features>.h5 [--resume]\n"
        "       wmvs label eval --help\n"
        "Fits the D→32 channel map on training frames, then per trajectory segments the goal image once,\n"
        "associates the initial image, tracks every frame causally and writes the 33×32×32 adapter input\n"
        "(float16), e_t, m_t, match and inlier counts and the mask warp; σ is fitted on the training split\n"
        "at the end. Layout: data/README.md. The output is never overwritten: Ctrl-C finishes the current\n"
        "trajectories and exits 130; --resume continues.\n");
    return 0;
  }
  const std::string config = required(a, "config"), raw = required(a, "raw"), out = required(a, "out");
  const wm::data::LabelConfig cfg = wm::data::load_label_config(config);
  std::signal(SIGINT, on_signal);
  std::signal(SIGTERM, on_signal);
  auto reader = wm::data::RawDatasetReader::open(raw);
  wm::Progress progress("label", reader->size(), "traj");
  reader.reset();
  const auto start = std::chrono::steady_clock::now();
  int64_t frames = 0;
  const bool complete = wm::data::label_dataset(
      cfg, raw, out, a.opts.count("resume") > 0, g_stop, [&](const wm::data::LabelProgress& p) {
        frames = p.frames;
        const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
        char note[64];
        std::snprintf(note, sizeof note, "%.1f frames/s", double(p.frames) / s);
        progress.update(p.done, note);
      });
  if (!complete) {
    std::fprintf(stderr, "\ninterrupted: %s is valid but unfinished; continue with --resume\n", out.c_str());
    return 130;
  }
  const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  char note[160];
  std::snprintf(note, sizeof note, "%s (%lld frames this run, %.1f frames/s)", out.c_str(), (long long)frames,
                s > 0 ? double(frames) / s : 0.0);
  progress.finish(note);
  return 0;
}

int config_stage(const std::string& path) {
  wm::ConfigReader root(wm::train::load_config_with_base(path), path);
  return int(root.integer_in("stage", 1, 2));
}

// --features, --out and --world-model (Stage 2), shared by train and eval.
wm::train::Stage2RunOptions stage_run_options(const Args& a) {
  wm::train::Stage2RunOptions run;
  if (auto it = a.opts.find("features"); it != a.opts.end()) run.features = it->second;
  if (auto it = a.opts.find("out"); it != a.opts.end()) run.out = it->second;
  if (auto it = a.opts.find("world-model"); it != a.opts.end()) run.world_model = it->second;
  return run;
}

int cmd_train(int argc, char** argv) {
  Args a = parse(argc, argv, 2, {"resume"}, {"config", "features", "out", "world-model"});
  if (a.help) {
    std::printf(
        "usage: wmvs train --config configs/<paper|quick>/stage<1|2>.json [--features F] [--out DIR] "
        "[--resume]\n"
        "                  [--world-model W]\n"
        "Trains the stage the config names on the feature file's training split, validating every epoch on\n"
        "its validation split with early stopping:\n"
        "  \"stage\": 1  the world model (adapter, temporal encoder, dynamics, error head);\n"
        "  \"stage\": 2  the policy, with the Stage 1 world model frozen: its config is world_model.config, "
        "its\n"
        "              weights world_model.weights (default <Stage 1 out>/best.safetensors; --world-model W\n"
        "              overrides). Weights of another stage, model size or dataset are refused.\n"
        "DIR (the config's \"out\" unless --out) receives checkpoint.safetensors (resume state),\n"
        "best.safetensors (best validation weights), metrics.jsonl and curves.png. Ctrl-C writes a "
        "checkpoint\n"
        "and exits 130; --resume continues it and ends with the weights an uninterrupted run would have\n"
        "(a Stage 2 resume also refuses a different world model).\n");
    return 0;
  }
  const std::string config = required(a, "config");
  wm::train::Stage2RunOptions run = stage_run_options(a);
  run.resume = a.opts.count("resume") > 0;
  run.stop = &g_stop;
  std::signal(SIGINT, on_signal);
  std::signal(SIGTERM, on_signal);
  wm::train::TrainResult r;
  std::string dir;
  if (config_stage(config) == 1) {
    if (!run.world_model.empty())
      throw std::invalid_argument("--world-model is for Stage 2; " + config + " is a Stage 1 config");
    const wm::train::Stage1Config cfg = wm::train::load_stage1_config(config);
    r = wm::train::train_stage1(cfg, run);
    dir = wm::train::run_dir(cfg.out, run, config);
  } else {
    const wm::train::Stage2Config cfg = wm::train::load_stage2_config(config);
    r = wm::train::train_stage2(cfg, run);
    dir = wm::train::run_dir(cfg.out, run, config);
  }
  if (r.interrupted) {
    std::fprintf(stderr, "interrupted at step %lld: continue with --resume\n", (long long)r.steps);
    return 130;
  }
  std::printf(
      "%s: %s after %lld epochs (%lld steps); best validation objective %.6g at epoch %lld; weights in "
      "%s/best.safetensors\n",
      config.c_str(), r.already_done ? "already finished" : ("stopped: " + r.stop_reason).c_str(),
      (long long)r.epochs, (long long)r.steps, r.best_objective, (long long)r.best_epoch + 1, dir.c_str());
  return 0;
}

int cmd_eval(int argc, char** argv) {
  Args a = parse(argc, argv, 2, {}, {"config", "features", "out", "split", "world-model"});
  if (a.help) {
    std::printf(
        "usage: wmvs eval --config <stage config> --split test [--features F] [--out DIR] [--world-model W]\n"
        "Evaluates the best weights of the run the config names on a split (train, val or test; default "
        "test):\n"
        "Stage 1: next-latent smooth-L1 and cosine, per-component MAE of the current and predicted next "
        "error\n"
        "in σ units with the \"no change\" and \"mean\" baselines, per-trajectory Spearman ρ of d(ê) vs "
        "d(e),\n"
        "and the sign accuracy of predicted progress.\n"
        "Stage 2: action MAE / smooth-L1 per joint against the logged actions (with \"zero action\" and\n"
        "\"training-mean action\" rows), L_next of the world model's predicted next error under the "
        "policy's\n"
        "action (and under the logged and a zero action), and the share of imagined K-step rollouts that\n"
        "contract, d(ê_K) < d(ê_0) with ê_0 = g(z_t, z_g), and that satisfy the hinge of L_contract at "
        "every\n"
        "k, d(ê_k) <= ρ^k·d(e_t) + ε.\n"
        "Writes eval_<split>.md/.json and curves.png into the run directory and prints the Markdown.\n"
        "See also: wmvs eval-table (several Stage 2 runs in one table).\n");
    return 0;
  }
  const std::string config = required(a, "config");
  const wm::train::Stage2RunOptions run = stage_run_options(a);
  const std::string split = a.opts.count("split") ? a.opts["split"] : "test";
  std::string md;
  if (config_stage(config) == 1 && !run.world_model.empty())
    throw std::invalid_argument("--world-model is for Stage 2; " + config + " is a Stage 1 config");
  if (config_stage(config) == 1)
    wm::train::evaluate_stage1_run(wm::train::load_stage1_config(config), run, split, &md);
  else
    wm::train::evaluate_stage2_run(wm::train::load_stage2_config(config), run, split, &md);
  std::printf("%s", md.c_str());
  return 0;
}

int cmd_eval_table(int argc, char** argv) {
  Args a = parse(argc, argv, 2, {}, {"features", "split", "table"});
  if (a.help) {
    std::printf(
        "usage: wmvs eval-table --table out.md [--split test] [--features F] <stage 2 config>...\n"
        "Evaluates the best weights of each Stage 2 run (each config's \"out\" and world model; what\n"
        "wmvs eval --config C does, writing each run's eval_<split>.md/.json) and writes one Markdown "
        "table,\n"
        "a row per config in the order given: action MAE and smooth-L1, L_next, next-error MAE, the share "
        "of\n"
        "contracting imagined rollouts and of rollouts satisfying the hinge at every k, L_contract. E.g.\n"
        "  wmvs eval-table --table runs/quick/stage2_table.md configs/quick/stage2.json \\\n"
        "      configs/quick/stage2_no_future_alignment.json configs/quick/stage2_bc_only.json \\\n"
        "      configs/quick/stage2_no_error_guidance.json\n"
        "The table is written atomically and printed.\n");
    return 0;
  }
  const std::string table = required(a, "table");
  if (a.positional.empty()) throw std::invalid_argument("eval-table: name at least one Stage 2 config");
  const std::string split = a.opts.count("split") ? a.opts["split"] : "test";
  wm::train::Stage2RunOptions run;
  if (a.opts.count("features")) run.features = a.opts["features"];
  std::vector<std::pair<std::string, nlohmann::json>> rows;
  for (const std::string& config : a.positional) {
    if (config_stage(config) != 2) throw std::invalid_argument(config + ": eval-table takes Stage 2 configs");
    std::fprintf(stderr, "eval-table: %s\n", config.c_str());
    rows.emplace_back(
        config, wm::train::evaluate_stage2_run(wm::train::load_stage2_config(config), run, split, nullptr));
  }
  const std::string md = wm::train::stage2_comparison_markdown(rows);
  wm::train::write_text_atomic(table, md);
  std::printf("%s", md.c_str());
  return 0;
}

int cmd_export(int argc, char** argv) {
  Args a = parse(argc, argv, 2, {}, {"stage1", "stage2", "features", "out"});
  if (a.help) {
    std::printf(
        "usage: wmvs export --stage1 <run1>/best.safetensors --stage2 <run2>/best.safetensors \\\n"
        "                   --features <features>.h5 --out model.wmvs\n"
        "Writes the runtime model: the frozen adapter, encoder, dynamics, error head and policy weights,\n"
        "the model configs, σ, the channel map, the backbone's identity and the tracker settings of the\n"
        "feature file, a format version and a checksum, as safetensors with JSON metadata (PyTorch's\n"
        "safetensors.torch.load_file reads it). Refuses weights of the wrong stage, a policy trained\n"
        "against another world model, and a feature file other than the one they were trained on.\n"
        "The file is written atomically.\n");
    return 0;
  }
  wm::train::ExportRequest r{required(a, "stage1"), required(a, "stage2"), required(a, "features"),
                             required(a, "out")};
  const std::string checksum = wm::train::export_model(r);
  std::printf("wrote %s (%s)\n", r.out.c_str(), checksum.c_str());
  return 0;
}

int cmd_trials(int argc, char** argv) {
  Args a = parse(argc, argv, 2, {"sample-only"},
                 {"config", "model", "baseline", "weights", "out", "method", "survey"});
  if (a.help) {
    std::printf(
        "usage: wmvs trials --config configs/eval/<name>.json --model model.wmvs [--out DIR] [--method "
        "NAME]\n"
        "       wmvs trials --config configs/eval/<name>.json --baseline configs/baselines/<b>.json\n"
        "                   [--weights vsnet.safetensors] [--out DIR] [--method NAME]\n"
        "       wmvs trials --config configs/eval/<name>.json (--sample-only | --survey N)\n"
        "Runs the config's N closed-loop trials (\"trials\", 30 by default) of the deployment runtime on\n"
        "the simulated rig, as wmvs-servo drives it, from seeded start/goal pairs that are the same for\n"
        "every model (corner RMSE, TCP translation and rotation between the endpoints inside the config's\n"
        "\"sampler\" ranges, the tag detected at both). An external evaluator sees only AprilTag detections\n"
        "on the frames the controller was given: E_corner, E_tag and the tag's PnP pose error per control\n"
        "cycle; the shared stopping supervisor ends a trial when E_tag has not reached a new minimum for\n"
        "50 updates or the corners are missing for 30 frames, and \"max_duration_s\" (simulated) caps it. A\n"
        "safety stop of the runtime ends the trial and is recorded. The TCP error from forward kinematics\n"
        "is recorded for evaluation only (the zero-shot / background studies, and the only error of\n"
        "targets without a tag).\n"
        "\n"
        "Writes into --out (default: the config's \"out\"): report.md (Table II row for --method, default\n"
        "\"WM-VS\", beside the paper's rows; TCP errors at the best frame; per-trial list), report.json\n"
        "(aggregate, per-trial summaries, the config), trials/<k>.jsonl (one line per control cycle, then\n"
        "a summary line), corner_rmse.png (Fig. 4), consistency.png (Fig. 5: d(e_hat) vs E_tag),\n"
        "tcp_translation.png and best_frame_<k>.png (Fig. 3: initial red, desired green, detected\n"
        "yellow). Progress goes to stderr. Ctrl-C stops the current trial, drops it, writes the partial\n"
        "report of the completed trials and exits 130.\n"
        "\n"
        "--baseline runs one of the paper's baselines (SPEC §9) on the same pairs, loop, limits and\n"
        "evaluator instead of a model: moment-vs (ViSP image moments of its own tag detection, plane from\n"
        "PnP), ibvs (4-point IBVS on the tag corners), vit-vs (dense-descriptor correspondences, depth from\n"
        "the rig's depth image: the camera becomes RGB-D for this method only), vsnet (the Siamese network\n"
        "of `wmvs train-vsnet`; --weights overrides the config's vsnet.weights). Each maps its camera\n"
        "velocity (or SE(3) step) to joints through the camera extrinsics and the arm's Jacobian.\n"
        "\n"
        "One method per run; to compare methods, run each into its own --out with its --method and merge:\n"
        "  wmvs trials --config configs/eval/default.json --model full.wmvs --method WM-VS --out "
        "runs/eval/full\n"
        "  wmvs trials --config configs/eval/default.json --model bc.wmvs --method BC-only --out "
        "runs/eval/bc\n"
        "  wmvs trials-table --out runs/eval/table2.md runs/eval/full/report.json runs/eval/bc/report.json\n"
        "\n"
        "  --sample-only  print the sampled pairs (no model needed) and exit\n"
        "  --survey N     N joint-space draws: what corner RMSE / TCP translation / rotation the workspace\n"
        "                 reaches with both tags in view, against the configured ranges (no rendering)\n");
    return 0;
  }
  const std::string config = required(a, "config");
  const wm::train::TrialsConfig cfg = wm::train::load_trials_config(config);
  if (a.opts.count("survey")) {
    std::printf("%s",
                wm::train::survey_workspace(cfg.sampler, cfg.rig, std::stoll(a.opts["survey"])).c_str());
    return 0;
  }
  if (a.opts.count("sample-only")) {
    const auto t0 = std::chrono::steady_clock::now();
    const auto pairs = wm::train::sample_trial_pairs(cfg.sampler, cfg.rig, cfg.trials);
    std::printf(
        "| trial | corner RMSE (px) | TCP translation (mm) | TCP rotation (deg) | draws "
        "|\n|---|---|---|---|---|\n");
    for (const auto& p : pairs)
      std::printf("| %lld | %.1f | %.1f | %.1f | %lld |\n", (long long)p.index, p.corner_rmse_px,
                  p.translation_mm, p.rotation_deg, (long long)p.attempts);
    std::fprintf(stderr, "sampled %zu pairs in %.1f s\n", pairs.size(),
                 std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
    return 0;
  }
  const bool baseline = a.opts.count("baseline") > 0;
  if (baseline == (a.opts.count("model") > 0))
    throw std::invalid_argument("trials: give exactly one of --model and --baseline");
  if (a.opts.count("weights") && !baseline)
    throw std::invalid_argument("trials: --weights goes with --baseline (a vsnet baseline)");
  const std::string out = a.opts.count("out") ? a.opts["out"] : cfg.out;
  wm::train::TrialsRun run;
  run.config_path = config;
  std::unique_ptr<wm::deploy::FrozenModel> model;
  std::unique_ptr<wm::train::TrialMethod> method;
  if (baseline) {
    wm::train::BaselineConfig b = wm::train::load_baseline_config(a.opts["baseline"]);
    if (a.opts.count("weights")) b.weights = a.opts["weights"];
    run.method = a.opts.count("method") ? a.opts["method"] : wm::train::baseline_display_name(b.method);
    run.model_path = b.method == "vsnet" ? b.weights : a.opts["baseline"];
    run.method_config = b.json;
    method = wm::train::make_baseline_method(b);
  } else {
    run.model_path = a.opts["model"];
    run.method = a.opts.count("method") ? a.opts["method"] : "WM-VS";
    model = std::make_unique<wm::deploy::FrozenModel>(run.model_path);
    method = std::make_unique<wm::train::LearnedMethod>(*model);
  }
  std::signal(SIGINT, on_signal);
  std::signal(SIGTERM, on_signal);
  wm::Progress progress("trials", cfg.trials, "trial");
  run = wm::train::run_trials(
      cfg, *method, run, out, g_stop,
      [&](int64_t done, int64_t, const std::string& note) { progress.update(done, note); });
  if (run.interrupted) {
    std::fprintf(stderr, "\ninterrupted: partial report of %zu of %lld trials in %s\n", run.results.size(),
                 (long long)run.planned, out.c_str());
    return 130;
  }
  progress.finish(out + "/report.md");
  std::ifstream md(out + "/report.md");
  std::printf("%s",
              std::string(std::istreambuf_iterator<char>(md), std::istreambuf_iterator<char>()).c_str());
  return 0;
}

int cmd_trials_table(int argc, char** argv) {
  Args a = parse(argc, argv, 2, {}, {"out"});
  if (a.help) {
    std::printf(
        "usage: wmvs trials-table --out table.md <run>/report.json...\n"
        "Merges `wmvs trials` runs (each one model, named by its --method) into one Table II: a row per\n"
        "report in the order given, then the paper's rows for reference. Written atomically and printed.\n");
    return 0;
  }
  const std::string out = required(a, "out");
  if (a.positional.empty()) throw std::invalid_argument("trials-table: name at least one report.json");
  const std::string md = wm::train::trials_table_markdown(a.positional);
  wm::train::write_text_atomic(out, md);
  std::printf("%s", md.c_str());
  return 0;
}

int cmd_train_vsnet(int argc, char** argv) {
  Args a = parse(argc, argv, 2, {"resume"}, {"config", "raw", "out"});
  if (a.help) {
    std::printf(
        "usage: wmvs train-vsnet --config configs/baselines/vsnet.json --raw <raw>.h5 --out DIR [--resume]\n"
        "Trains the VSNet-E2H baseline (paper §IV-B): a Siamese AlexNet-style network that regresses the\n"
        "relative TCP pose (translation + unit quaternion) from a current and a desired image. Samples are\n"
        "pairs of frames (i, j) of one trajectory of the raw dataset's training split, labelled\n"
        "tool(q_i)^-1 * tool(q_j) by the RM75 forward kinematics of the logged joint states, with the tool\n"
        "offset the dataset was collected with (never the simulator's ground truth). Frames are decoded and\n"
        "downscaled once. Validation every epoch on the validation split with early stopping; Ctrl-C writes "
        "a\n"
        "checkpoint and exits 130, --resume continues it.\n"
        "DIR (the config's \"out\" unless --out; --raw overrides data.raw) receives:\n"
        "  vsnet.safetensors  the best validation weights with their config (what VsnetEstimator loads)\n"
        "  report.json/.md    translation (mm) and rotation (deg) errors on the test split\n"
        "  checkpoint.safetensors, best.safetensors, metrics.jsonl, curves.png  (the training run)\n");
    return 0;
  }
  const std::string config = required(a, "config");
  const wm::train::VsNetTrainConfig cfg = wm::train::load_vsnet_config(config);
  wm::train::VsNetRunOptions run;
  if (auto it = a.opts.find("raw"); it != a.opts.end()) run.raw = it->second;
  if (auto it = a.opts.find("out"); it != a.opts.end()) run.out = it->second;
  run.resume = a.opts.count("resume") > 0;
  run.stop = &g_stop;
  std::signal(SIGINT, on_signal);
  std::signal(SIGTERM, on_signal);
  const wm::train::VsNetRunResult r = wm::train::train_vsnet(cfg, run);
  if (r.train.interrupted) {
    std::fprintf(stderr, "interrupted at step %lld: continue with --resume\n", (long long)r.train.steps);
    return 130;
  }
  const nlohmann::json& f = r.report["to_final"];
  std::printf(
      "%s: %s after %lld epochs (%lld steps) in %.0f s; weights in %s\n"
      "test split, every frame vs the last frame (%lld pairs): translation %.1f mm, rotation %.2f deg "
      "(mean);\n"
      "report in %s/report.md\n",
      config.c_str(), r.train.already_done ? "already finished" : ("stopped: " + r.train.stop_reason).c_str(),
      (long long)r.train.epochs, (long long)r.train.steps, r.seconds, r.weights.c_str(),
      (long long)f["pairs"].get<int64_t>(), f["translation_mm"]["mean"].get<double>(),
      f["rotation_deg"]["mean"].get<double>(), r.run_dir.c_str());
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  if (argc < 2 || !std::strcmp(argv[1], "--help") || !std::strcmp(argv[1], "-h")) {
    std::printf("%s", kUsage);
    return argc < 2 ? 2 : 0;
  }
  std::string cmd = argv[1];
  wm::keep_freed_memory();
  try {
    if (cmd == "collect") return cmd_collect(argc, argv);
    if (cmd == "data") return cmd_data(argc, argv);
    if (cmd == "label") return cmd_label(argc, argv);
    if (cmd == "train") return cmd_train(argc, argv);
    if (cmd == "eval") return cmd_eval(argc, argv);
    if (cmd == "eval-table") return cmd_eval_table(argc, argv);
    if (cmd == "export") return cmd_export(argc, argv);
    if (cmd == "trials") return cmd_trials(argc, argv);
    if (cmd == "trials-table") return cmd_trials_table(argc, argv);
    if (cmd == "train-vsnet") return cmd_train_vsnet(argc, argv);
    std::fprintf(stderr, "wmvs: unknown command '%s'\n\n%s", cmd.c_str(), kUsage);
    return 2;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "wmvs %s: error: %s\n", cmd.c_str(), e.what());
    return 1;
  }
}
