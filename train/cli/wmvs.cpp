// wmvs: the project's command-line tool. Subcommands: collect, data info, data import.
#include <atomic>
#include <csignal>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <map>
#include <string>
#include <vector>

#include "core/progress.h"
#include "data/dataset_info.h"
#include "data/importer.h"
#include "data/raw_dataset.h"
#include "train/collect.h"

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

}  // namespace

int main(int argc, char** argv) {
  if (argc < 2 || !std::strcmp(argv[1], "--help") || !std::strcmp(argv[1], "-h")) {
    std::printf("%s", kUsage);
    return argc < 2 ? 2 : 0;
  }
  std::string cmd = argv[1];
  try {
    if (cmd == "collect") return cmd_collect(argc, argv);
    if (cmd == "data") return cmd_data(argc, argv);
    std::fprintf(stderr, "wmvs: unknown command '%s'\n\n%s", cmd.c_str(), kUsage);
    return 2;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "wmvs %s: error: %s\n", cmd.c_str(), e.what());
    return 1;
  }
}
