// GEMM front end: argument normalization, threading decisions, batching, and the portable back end used
// when the build has no AVX-512 (the packed AVX-512 back end lives in core/gemm_avx512.cpp).
#include "core/gemm.h"

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <utility>

#include "core/gemm_internal.h"

namespace wm::gemm {
namespace {

using detail::Problem;

// Starting a parallel region and splitting the packing costs ~5 us on these VMs; below this much work per
// extra thread, staying on one thread is faster (measured crossover: ~3 MFLOP, e.g. 96^3 is faster on one
// thread, 128^3 on two).
constexpr double kMinFlopsPerThread = 1.5e6;

int threads_for(int64_t M, int64_t N, int64_t K, int max_threads) {
  if (max_threads <= 1) return 1;
  const double flops = 2.0 * double(M) * double(N) * double(K);
  return int(std::clamp<double>(std::floor(flops / kMinFlopsPerThread), 1.0, double(max_threads)));
}

int available_threads() { return omp_in_parallel() ? 1 : omp_get_max_threads(); }

// C (M,N) = beta * C, where beta == 0 writes zeros (C may hold NaN).
template <class T>
void scale_c(int64_t M, int64_t N, T beta, T* C, int64_t rs_c, int64_t cs_c) {
  for (int64_t i = 0; i < M; ++i) {
    for (int64_t j = 0; j < N; ++j) {
      T& c = C[i * rs_c + j * cs_c];
      c = beta == T(0) ? T(0) : beta * c;
    }
  }
}

#ifndef __AVX512F__
// Portable back end: rows of C are independent; each row is built 64 columns at a time in a local
// accumulator with k ascending, so the result does not depend on the thread count.
// Rows [i0, i1) of C (M,N) = alpha * A (M,K) · B (K,N) + beta * C.
template <class T>
void portable_rows(const Problem<T>& p, int64_t i0, int64_t i1) {
  constexpr int64_t kNB = 64;
  T acc[kNB] = {};
  for (int64_t i = i0; i < i1; ++i) {
    for (int64_t j0 = 0; j0 < p.N; j0 += kNB) {
      const int64_t nb = p.N - j0 < kNB ? p.N - j0 : kNB;
      std::fill(acc, acc + nb, T(0));
      for (int64_t k = 0; k < p.K; ++k) {
        const T a = p.A[i * p.rs_a + k * p.cs_a];
        const T* b = p.B + k * p.rs_b + j0 * p.cs_b;
        // (GCC versions this loop for cs_b == 1 and vectorizes it.)
        for (int64_t j = 0; j < nb; ++j) acc[j] += a * b[j * p.cs_b];
      }
      for (int64_t j = 0; j < nb; ++j) {
        T& c = p.C[i * p.rs_c + (j0 + j) * p.cs_c];
        c = p.beta == T(0) ? p.alpha * acc[j] : p.alpha * acc[j] + p.beta * c;
      }
    }
  }
}

template <class T>
void gemm_portable(const Problem<T>& p, int threads) {
  if (threads <= 1) {
    portable_rows(p, 0, p.M);
    return;
  }
#pragma omp parallel num_threads(threads)
  {
    const int64_t t = omp_get_thread_num(), nt = omp_get_num_threads();
    portable_rows(p, p.M * t / nt, p.M * (t + 1) / nt);
  }
}
#endif

// The fused row sums outside the back end's loop nest, on the calling thread: the K == 0 and N == 0 cases,
// and every product of the portable back end.
template <class T>
void row_sums_on_one_thread(const Problem<T>& p) {
  if (T* sums = p.a_row_sums) {
    for (int64_t i = 0; i < p.M; ++i) {
      T s = p.a_row_sums_fresh ? T(0) : sums[i];
      for (int64_t k = 0; k < p.K; ++k) s += p.A[i * p.rs_a + k * p.cs_a];
      sums[i] = s;
    }
  }
}

// Single product on up to `max_threads` threads.
template <class T>
void gemm_one(Problem<T> p, int max_threads) {
  if (p.M <= 0 || p.N <= 0) return;
  if (p.K <= 0 || p.alpha == T(0)) {
    scale_c(p.M, p.N, p.beta, p.C, p.rs_c, p.cs_c);
    if (p.K <= 0) row_sums_on_one_thread(p);  // gemm_fused has alpha 1, so alpha == 0 never sums rows
    return;
  }
  // Strides of a dimension of extent 1 are never used; make them unit so the fast packing paths apply.
  if (p.K == 1) p.cs_a = p.rs_b = 1;
  if (p.N == 1) p.cs_b = p.cs_c = 1;
  // The kernels write C a row at a time; for column-major C compute C^T = B^T A^T instead.
  if (p.rs_c == 1 && p.cs_c != 1) {
    // C^T (N,M) = B^T (N,K) · A^T (K,M): B takes A's role and vice versa, every stride pair swaps.
    const T* a = p.A;
    const int64_t rs_a = p.rs_a, cs_a = p.cs_a;
    std::swap(p.M, p.N);
    p.A = p.B, p.rs_a = p.cs_b, p.cs_a = p.rs_b;
    p.B = a, p.rs_b = cs_a, p.cs_b = rs_a;
    std::swap(p.rs_c, p.cs_c);
  }
  const int threads = threads_for(p.M, p.N, p.K, max_threads);
#ifdef __AVX512F__
  detail::gemm_avx512(p, threads);
#else
  gemm_portable(p, threads);
  row_sums_on_one_thread(p);
#endif
}

template <class T>
void gemm_fused_impl(int64_t M, int64_t N, int64_t K, const T* A, int64_t rs_a, int64_t cs_a, const T* B,
                     int64_t rs_b, int64_t cs_b, T beta, T* C, int64_t rs_c, const GemmFusion<T>& fusion) {
  Problem<T> p{M, N, K, T(1), A, rs_a, cs_a, B, rs_b, cs_b, beta, C, rs_c, 1};
  p.a_row_sums = fusion.a_row_sums;
  p.a_row_sums_fresh = fusion.a_row_sums_fresh;
  if (M <= 0) return;
  if (N <= 0) {  // no C, but the row sums are still asked for
    row_sums_on_one_thread(p);
    return;
  }
  gemm_one(p, available_threads());
}

template <class T>
void gemm_batched_impl(int64_t batch, int64_t M, int64_t N, int64_t K, T alpha, const T* A, int64_t rs_a,
                       int64_t cs_a, int64_t stride_a, const T* B, int64_t rs_b, int64_t cs_b,
                       int64_t stride_b, T beta, T* C, int64_t rs_c, int64_t cs_c, int64_t stride_c) {
  if (batch <= 0) return;
  auto item = [&](int64_t b, int threads) {
    gemm_one(Problem<T>{M, N, K, alpha, A + b * stride_a, rs_a, cs_a, B + b * stride_b, rs_b, cs_b, beta,
                        C + b * stride_c, rs_c, cs_c},
             threads);
  };
  const int threads = available_threads();
  // Whole products per thread (no parallel region per product, each thread packs only its own operands)
  // when the products are too small to thread internally, or when they divide evenly enough over the
  // threads; otherwise, e.g. 3 big products on 2 threads, thread inside each product.
  const bool small = threads_for(M, N, K, threads) < threads;
  const bool over_batch =
      threads > 1 && batch >= threads && (small || batch % threads == 0 || batch >= 4 * int64_t(threads));
  if (over_batch) {
    // Static schedule: a fixed assignment, although each product's result does not depend on which thread
    // computes it anyway.
#pragma omp parallel for schedule(static) num_threads(threads)
    for (int64_t b = 0; b < batch; ++b) item(b, 1);
    return;
  }
  for (int64_t b = 0; b < batch; ++b) item(b, threads);
}

}  // namespace

void sgemm(int64_t M, int64_t N, int64_t K, float alpha, const float* A, int64_t rs_a, int64_t cs_a,
           const float* B, int64_t rs_b, int64_t cs_b, float beta, float* C, int64_t rs_c, int64_t cs_c) {
  gemm_one(Problem<float>{M, N, K, alpha, A, rs_a, cs_a, B, rs_b, cs_b, beta, C, rs_c, cs_c},
           available_threads());
}

void dgemm(int64_t M, int64_t N, int64_t K, double alpha, const double* A, int64_t rs_a, int64_t cs_a,
           const double* B, int64_t rs_b, int64_t cs_b, double beta, double* C, int64_t rs_c, int64_t cs_c) {
  gemm_one(Problem<double>{M, N, K, alpha, A, rs_a, cs_a, B, rs_b, cs_b, beta, C, rs_c, cs_c},
           available_threads());
}

void sgemm_batched(int64_t batch, int64_t M, int64_t N, int64_t K, float alpha, const float* A, int64_t rs_a,
                   int64_t cs_a, int64_t stride_a, const float* B, int64_t rs_b, int64_t cs_b,
                   int64_t stride_b, float beta, float* C, int64_t rs_c, int64_t cs_c, int64_t stride_c) {
  gemm_batched_impl(batch, M, N, K, alpha, A, rs_a, cs_a, stride_a, B, rs_b, cs_b, stride_b, beta, C, rs_c,
                    cs_c, stride_c);
}

void sgemm_fused(int64_t M, int64_t N, int64_t K, const float* A, int64_t rs_a, int64_t cs_a, const float* B,
                 int64_t rs_b, int64_t cs_b, float beta, float* C, int64_t rs_c,
                 const GemmFusion<float>& fusion) {
  gemm_fused_impl(M, N, K, A, rs_a, cs_a, B, rs_b, cs_b, beta, C, rs_c, fusion);
}

void dgemm_fused(int64_t M, int64_t N, int64_t K, const double* A, int64_t rs_a, int64_t cs_a,
                 const double* B, int64_t rs_b, int64_t cs_b, double beta, double* C, int64_t rs_c,
                 const GemmFusion<double>& fusion) {
  gemm_fused_impl(M, N, K, A, rs_a, cs_a, B, rs_b, cs_b, beta, C, rs_c, fusion);
}

void dgemm_batched(int64_t batch, int64_t M, int64_t N, int64_t K, double alpha, const double* A,
                   int64_t rs_a, int64_t cs_a, int64_t stride_a, const double* B, int64_t rs_b, int64_t cs_b,
                   int64_t stride_b, double beta, double* C, int64_t rs_c, int64_t cs_c, int64_t stride_c) {
  gemm_batched_impl(batch, M, N, K, alpha, A, rs_a, cs_a, stride_a, B, rs_b, cs_b, stride_b, beta, C, rs_c,
                    cs_c, stride_c);
}

}  // namespace wm::gemm
