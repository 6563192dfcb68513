#pragma once
// Threading helpers over OpenMP. Kernels call these instead of writing pragmas so that small problems
// stay on one thread and nested calls never oversubscribe.
#include <omp.h>

#include <algorithm>
#include <atomic>
#include <cstdint>

// `#pragma omp simd` cannot appear inside a macro argument (e.g. WM_DISPATCH); _Pragma can.
#define WM_SIMD _Pragma("omp simd")

namespace wm {

// Below this many scalar operations a parallel region costs more than it saves.
constexpr int64_t kParallelGrain = 32768;

inline int max_threads() { return omp_in_parallel() ? 1 : omp_get_max_threads(); }

// Calls f(begin, end) over [0, n) split into contiguous chunks, one per thread when `work` (an estimate
// of scalar operations) is large enough. Chunk boundaries depend only on n and the thread count.
template <class F>
void parallel_for(int64_t n, int64_t work, F&& f) {
  int threads = max_threads();
  if (threads <= 1 || work < kParallelGrain || n < 2) {
    if (n > 0) f(int64_t(0), n);
    return;
  }
  int nt = int(std::min<int64_t>(threads, n));
#pragma omp parallel num_threads(nt)
  {
    int t = omp_get_thread_num();
    int64_t b = n * t / nt, e = n * (t + 1) / nt;
    if (b < e) f(b, e);
  }
}

// Like parallel_for, but [0, n) is handed out in blocks of about n/(8·threads) to whichever thread asks
// next, so f(begin, end) runs several times per thread. On these VMs the host often slows one vCPU down,
// and with a static split the other then idles at the closing barrier. Only for loops whose results do
// not depend on which thread runs a block (disjoint outputs, scratch indexed by omp_get_thread_num()).
template <class F>
void parallel_for_dynamic(int64_t n, int64_t work, F&& f) {
  int threads = max_threads();
  if (threads <= 1 || work < kParallelGrain || n < 2) {
    if (n > 0) f(int64_t(0), n);
    return;
  }
  const int nt = int(std::min<int64_t>(threads, n));
  const int64_t block = std::max<int64_t>(1, n / (8 * int64_t(nt)));
  std::atomic<int64_t> next{0};
#pragma omp parallel num_threads(nt)
  for (int64_t b = next.fetch_add(block); b < n; b = next.fetch_add(block)) f(b, std::min(n, b + block));
}

}  // namespace wm
