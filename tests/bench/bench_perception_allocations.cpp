// Heap allocations of the runtime's perception per frame: TrackerPerception::process (backbone, causal
// tracking, ECC refinement, channel map) on simulated frames of an arm moving toward its goal. It counts
// at the malloc level, by replacing malloc and its relatives in this executable, so that OpenCV's own
// buffers (cv::fastMalloc) are seen, not only operator new; and it names the calls that allocate, by the
// outermost OpenCV function on the stack or else the first frame of this executable. The controller,
// limits and interpolator are covered by the counting-allocator test in tests/test_servo.cpp.
#include <cxxabi.h>
#include <execinfo.h>
#include <unistd.h>

#include <atomic>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <map>
#include <string>

extern "C" {
void* __libc_malloc(size_t);
void* __libc_calloc(size_t, size_t);
void* __libc_realloc(void*, size_t);
void* __libc_memalign(size_t, size_t);
void __libc_free(void*);
}

namespace {
constexpr int kMaxTraces = 4096, kDepth = 24;
std::atomic<bool> g_counting{false};
std::atomic<long> g_calls{0};
long g_sample_every = 1;
void* g_traces[kMaxTraces][kDepth];
int g_depths[kMaxTraces];
thread_local bool t_inside = false;  // backtrace() may allocate the first time

void count() {
  if (!g_counting.load(std::memory_order_relaxed) || t_inside) return;
  t_inside = true;
  const long k = g_calls.fetch_add(1);
  if (k % g_sample_every == 0 && k / g_sample_every < kMaxTraces)
    g_depths[k / g_sample_every] = backtrace(g_traces[k / g_sample_every], kDepth);
  t_inside = false;
}
}  // namespace

extern "C" {
void* malloc(size_t n) noexcept {
  count();
  return __libc_malloc(n);
}
void* calloc(size_t a, size_t b) noexcept {
  count();
  return __libc_calloc(a, b);
}
void* realloc(void* p, size_t n) noexcept {
  count();
  return __libc_realloc(p, n);
}
void free(void* p) noexcept { __libc_free(p); }
int posix_memalign(void** out, size_t alignment, size_t n) noexcept {
  count();
  *out = __libc_memalign(alignment, n);
  return *out ? 0 : 12;  // ENOMEM
}
void* aligned_alloc(size_t alignment, size_t n) noexcept {
  count();
  return __libc_memalign(alignment, n);
}
void* memalign(size_t alignment, size_t n) noexcept {
  count();
  return __libc_memalign(alignment, n);
}
}

#include "bench_common.h"
#include "bench_servo_rig.h"
#include "deploy/runtime/servo_perception.h"
#include "deploy/runtime/sim_goal.h"

using namespace wm;
using namespace wm::deploy;

namespace {

// A frame of this executable ("…/bench_perception_allocations(+0x1485da) [0x…]", its symbols not
// exported) → its function, from addr2line when that is installed.
std::string own_function(const std::string& s) {
  const size_t plus = s.find("(+"), close = s.find(')', plus);
  if (plus == std::string::npos || close == std::string::npos) return s;
  const std::string offset = s.substr(plus + 2, close - plus - 2);
  static std::map<std::string, std::string> resolved;
  if (const auto it = resolved.find(offset); it != resolved.end()) return it->second;
  const std::string cmd =
      "addr2line -Cfe /proc/" + std::to_string(getpid()) + "/exe " + offset + " 2>/dev/null";
  std::string name;
  if (FILE* p = popen(cmd.c_str(), "r")) {
    char line[1024];
    if (std::fgets(line, sizeof line, p)) name = line;
    pclose(p);
  }
  while (!name.empty() && (name.back() == '\n' || name.back() == ' ')) name.pop_back();
  if (const size_t a = name.find("(anonymous namespace)::"); a != std::string::npos) name.erase(a, 23);
  name = name.empty() || name == "??" ? "+" + offset : name.substr(0, name.find('('));
  return resolved[offset] = name;
}

// "libopencv_imgproc.so.406(_ZN2cv10warpAffine…+0x3cb) [0x…]" → "cv::warpAffine".
std::string frame_name(const char* symbol) {
  const std::string s = symbol;
  const size_t open = s.find('('), plus = s.find('+', open);
  if (open == std::string::npos || plus == std::string::npos) return s;
  const std::string mangled = s.substr(open + 1, plus - open - 1);
  if (mangled.empty()) return own_function(s);
  int status = 0;
  char* d = abi::__cxa_demangle(mangled.c_str(), nullptr, nullptr, &status);
  std::string out = status == 0 && d ? d : mangled;
  std::free(d);
  return out.substr(0, out.find('('));
}

}  // namespace

int main(int argc, char** argv) {
  int frames = 30, warmup = 5, top = 12;
  const int code =
      bench::Args(
          "bench_perception_allocations",
          "usage: bench_perception_allocations [--frames 30] [--warmup 5] [--top 12]\n"
          "Counts the heap allocations (malloc, calloc, realloc, posix_memalign, aligned_alloc, memalign)\n"
          "of TrackerPerception::process over --frames simulated frames after --warmup frames, and lists\n"
          "the --top calls they come from (the outermost OpenCV function, else the first frame of this\n"
          "executable), sampled. Prints a Markdown table and a JSON line.\n")
          .integer("--frames", frames, 1)
          .integer("--warmup", warmup, 1)
          .integer("--top", top, 1)
          .parse(argc, argv);
  if (code >= 0) return code;
  omp_set_num_threads(2);
  {
    void* warm[4];
    backtrace(warm, 4);  // loads the unwinder before counting starts
  }

  // The perception needs only the model file's backbone, tracker settings and channel map: one layer.
  const std::string path =
      (std::filesystem::temp_directory_path() / "bench_perception_allocations.wmvs").string();
  bench::write_random_model_file(path, 1);
  const FrozenModel model(path);
  std::vector<float> input(size_t(model.input_floats()));

  SimRig rig(bench::bench_rig_config(), bench::kBenchGoalQ);
  const GoalImage goal = render_sim_goal(rig, bench::kBenchGoalQ, model.info(), 1);
  const int total = warmup + frames;
  const std::vector<cv::Mat> rendered = bench::render_approach(rig, total);
  TrackerPerception perception(model, goal.rgb, goal.mask);

  // A first pass counts, a second samples stacks spread over all the calls.
  long counted = 0;
  int reliable = 0;
  for (int pass = 0; pass < 2; ++pass) {
    // Frame 0: the association in the first pass; in the second the tracker meets a jump back to it.
    perception.process(rendered[0], input.data());
    for (int k = 1; k < total; ++k) {
      if (k == warmup) g_calls = 0, g_counting = true;
      const bool ok = perception.process(rendered[size_t(k)], input.data());
      if (pass == 0 && k >= warmup) reliable += ok;
    }
    g_counting = false;
    if (pass == 0) counted = g_calls.load(), g_sample_every = std::max(1L, counted / kMaxTraces + 1);
  }
  const long samples = std::min<long>(kMaxTraces, g_calls.load() / g_sample_every);

  std::map<std::string, long> sites;
  for (long k = 0; k < samples; ++k) {
    char** symbols = backtrace_symbols(g_traces[k], g_depths[k]);
    std::string opencv, ours;
    for (int d = 2; d < g_depths[k] && symbols; ++d) {
      const std::string s = symbols[d];
      if (s.find("bench_perception_allocations") != std::string::npos) {
        ours = frame_name(symbols[d]);
        break;
      }
      if (s.find("libopencv") != std::string::npos && s.find("_ZN2cv") != std::string::npos) {
        const std::string name = frame_name(symbols[d]);
        if (name.find("parallel_for") == std::string::npos && name.find("Mat::create") == std::string::npos &&
            name.find("fastMalloc") == std::string::npos)
          opencv = name;  // keeps the outermost one
      }
    }
    if (ours.empty()) ours = "an OpenCV worker thread";
    sites[opencv.empty() ? ours : opencv + " (from " + ours + ")"] += g_sample_every;
    std::free(symbols);
  }
  std::vector<std::pair<long, std::string>> ranked;
  for (const auto& [name, n] : sites) ranked.emplace_back(n, name);
  std::sort(ranked.rbegin(), ranked.rend());

  std::printf("| perception frames %d..%d | allocations | per frame |\n|---|---:|---:|\n", warmup + 1, total);
  std::printf("| all | %ld | %.0f |\n", counted, double(counted) / frames);
  for (int i = 0; i < std::min<int>(top, int(ranked.size())); ++i)
    std::printf("| %s | ≈ %ld | ≈ %.0f |\n", ranked[size_t(i)].second.c_str(), ranked[size_t(i)].first,
                double(ranked[size_t(i)].first) / frames);
  std::printf("\nreliable estimates: %d of %d counted frames; sites sampled every %ld calls\n", reliable,
              frames, g_sample_every);
  std::printf("{\"allocations\": %ld, \"frames\": %d, \"per_frame\": %.1f}\n", counted, frames,
              double(counted) / frames);
  return 0;
}
