// Internal interface between the GEMM front end (core/gemm.cpp) and its back ends. Not for other callers.
#pragma once

#include <cstdint>

namespace wm::gemm::detail {

// A normalized problem: M, N, K >= 1, alpha != 0, C does not alias A or B. The back ends compute
// C = alpha * A·B + beta * C with beta == 0 meaning "C is write-only".
template <class T>
struct Problem {
  int64_t M, N, K;
  T alpha;
  const T* A;
  int64_t rs_a, cs_a;
  const T* B;
  int64_t rs_b, cs_b;
  T beta;
  T* C;
  int64_t rs_c, cs_c;
  // Optional fused row sums (gemm_fused, row-major C only): a_row_sums[i] += sum over k of A(i,k), starting
  // from zero when a_row_sums_fresh. In a thread's sub-problem it points at that sub-problem's first row, or
  // is null for the threads of a split product that must not sum.
  T* a_row_sums = nullptr;
  bool a_row_sums_fresh = false;
};

// GotoBLAS-style packed GEMM with AVX-512 micro-kernels, run on `threads` OpenMP threads (1 = on the
// calling thread, no parallel region). Only defined in builds with __AVX512F__.
template <class T>
void gemm_avx512(const Problem<T>& p, int threads);

}  // namespace wm::gemm::detail
