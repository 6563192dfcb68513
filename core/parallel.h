#pragma once
// Threading helpers over OpenMP. Kernels call these instead of writing pragmas so that small problems
// stay on one thread and nested calls never oversubscribe.
#include <omp.h>

#include <algorithm>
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

}  // namespace wm
