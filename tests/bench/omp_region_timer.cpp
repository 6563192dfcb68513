// LD_PRELOAD library that times every OpenMP parallel region (libgomp's GOMP_parallel, which the engine's
// `#pragma omp parallel` and `parallel for schedule(static)` compile to), keyed by the outlined function, and
// writes one line per function at exit: address offset in its object, total seconds, calls. Time between
// regions is what the calling thread spends alone. tests/bench/region_profile.py runs a command under it and
// turns the lines into a table with function names. Regions opened through other entry points (dynamic
// `omp for` schedules) are not seen. OMP_REGION_TIMER_SKIP_MS=D leaves out the regions that start within D ms
// of the first one (a benchmark's set-up and warm-up).
#include <dlfcn.h>
#include <link.h>

#include <atomic>
#include <cstdio>
#include <cstdlib>
#include <ctime>

namespace {

using Outlined = void (*)(void*);
using Parallel = void (*)(Outlined, void*, unsigned, unsigned);

constexpr int kSlots = 4096;
void* keys[kSlots];
double seconds[kSlots];
long calls[kSlots];
double first_start = 0, counted_start = 0, last_end = 0, inside = 0;
int depth = 0;  // nested regions are counted inside their parent only

double now() {
  timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return double(t.tv_sec) + double(t.tv_nsec) * 1e-9;
}

void record(void* fn, double t) {
  unsigned h = unsigned(reinterpret_cast<uintptr_t>(fn) >> 4) % kSlots;
  for (int probe = 0; probe < kSlots; ++probe, h = (h + 1) % kSlots) {
    if (keys[h] == nullptr) keys[h] = fn;
    if (keys[h] == fn) {
      seconds[h] += t;
      ++calls[h];
      return;
    }
  }
}

__attribute__((destructor)) void report() {
  const char* path = std::getenv("OMP_REGION_TIMER_OUT");
  FILE* f = path ? std::fopen(path, "w") : stderr;
  if (!f) return;
  for (int i = 0; i < kSlots; ++i) {
    if (!keys[i]) continue;
    Dl_info info{};
    dladdr(keys[i], &info);
    const char* object = info.dli_fname ? info.dli_fname : "?";
    const auto offset = reinterpret_cast<uintptr_t>(keys[i]) - reinterpret_cast<uintptr_t>(info.dli_fbase);
    std::fprintf(f, "region %s 0x%lx %.9f %ld\n", object, static_cast<unsigned long>(offset), seconds[i],
                 calls[i]);
  }
  std::fprintf(f, "total %.9f %.9f\n", inside, counted_start > 0 ? last_end - counted_start : 0.0);
  if (f != stderr) std::fclose(f);
}

}  // namespace

extern "C" void GOMP_parallel(Outlined fn, void* data, unsigned threads, unsigned flags) {
  static Parallel real = reinterpret_cast<Parallel>(dlsym(RTLD_NEXT, "GOMP_parallel"));
  if (depth > 0) {
    real(fn, data, threads, flags);
    return;
  }
  static const double skip = std::getenv("OMP_REGION_TIMER_SKIP_MS")
                                 ? std::atof(std::getenv("OMP_REGION_TIMER_SKIP_MS")) * 1e-3
                                 : 0.0;
  ++depth;
  const double t0 = now();
  if (first_start == 0) first_start = t0;
  real(fn, data, threads, flags);
  const double t1 = now();
  --depth;
  if (t0 - first_start < skip) return;
  if (counted_start == 0) counted_start = t0;
  last_end = t1;
  inside += t1 - t0;
  record(reinterpret_cast<void*>(fn), t1 - t0);
}
