// General matrix multiply (GEMM) for fp32 and fp64 on strided matrices.
//
//   C = alpha * A·B + beta * C,   A (M,K), B (K,N), C (M,N)
//
// Every matrix is described by a base pointer and two element strides:
//   A(i,k) = A[i*rs_a + k*cs_a],  B(k,j) = B[k*rs_b + j*cs_b],  C(i,j) = C[i*rs_c + j*cs_c].
// A transpose is expressed by swapping the two strides, so one entry point covers NN/NT/TN/TT and any
// other layout (non-unit strides in both directions work too, just slower). Row- and column-major A and
// B are fast paths; C may be row- or column-major at full speed.
//
// Semantics:
//   * beta == 0 means C is write-only: whatever C holds (including NaN/Inf) is ignored.
//   * K == 0 (or alpha == 0) gives C = beta * C (again with beta == 0 meaning "write zeros").
//   * Results are deterministic: the summation order of every C element depends only on the shape
//     (never on the thread count or the run), so repeated calls give bitwise equal results.
//   * Multi-threaded with OpenMP (omp_get_max_threads() threads) for large enough problems; when called
//     from inside an OpenMP parallel region it runs single-threaded on the calling thread.
//   * C must not alias A or B.
#pragma once

#include <cstdint>
#include <type_traits>

namespace wm::gemm {

void sgemm(int64_t M, int64_t N, int64_t K, float alpha, const float* A, int64_t rs_a, int64_t cs_a,
           const float* B, int64_t rs_b, int64_t cs_b, float beta, float* C, int64_t rs_c, int64_t cs_c);
void dgemm(int64_t M, int64_t N, int64_t K, double alpha, const double* A, int64_t rs_a, int64_t cs_a,
           const double* B, int64_t rs_b, int64_t cs_b, double beta, double* C, int64_t rs_c, int64_t cs_c);

// `batch` independent products; product b uses A + b*stride_a, B + b*stride_b, C + b*stride_c.
// Small matrices are distributed over threads one whole product at a time; large ones are threaded
// internally, one product after another.
void sgemm_batched(int64_t batch, int64_t M, int64_t N, int64_t K, float alpha, const float* A, int64_t rs_a,
                   int64_t cs_a, int64_t stride_a, const float* B, int64_t rs_b, int64_t cs_b,
                   int64_t stride_b, float beta, float* C, int64_t rs_c, int64_t cs_c, int64_t stride_c);
void dgemm_batched(int64_t batch, int64_t M, int64_t N, int64_t K, double alpha, const double* A,
                   int64_t rs_a, int64_t cs_a, int64_t stride_a, const double* B, int64_t rs_b, int64_t cs_b,
                   int64_t stride_b, double beta, double* C, int64_t rs_c, int64_t cs_c, int64_t stride_c);

// Templated front ends for code written against a generic scalar type T (float or double). alpha and beta
// are non-deduced so that gemm(..., 1.0, A_float, ...) picks T from the pointers.
template <class T>
void gemm(int64_t M, int64_t N, int64_t K, std::type_identity_t<T> alpha, const T* A, int64_t rs_a,
          int64_t cs_a, const T* B, int64_t rs_b, int64_t cs_b, std::type_identity_t<T> beta, T* C,
          int64_t rs_c, int64_t cs_c) {
  static_assert(std::is_same_v<T, float> || std::is_same_v<T, double>, "gemm supports float and double");
  if constexpr (std::is_same_v<T, float>) {
    sgemm(M, N, K, alpha, A, rs_a, cs_a, B, rs_b, cs_b, beta, C, rs_c, cs_c);
  } else {
    dgemm(M, N, K, alpha, A, rs_a, cs_a, B, rs_b, cs_b, beta, C, rs_c, cs_c);
  }
}

// Work fused into one product that would otherwise take another pass over A (and another parallel region).
template <class T>
struct GemmFusion {
  // When set: a_row_sums[i] += sum over k of A(i,k), k ascending one addition at a time (the order of a
  // plain loop over k), read from the packed panels. `a_row_sums_fresh` starts the sums at zero instead.
  T* a_row_sums = nullptr;
  bool a_row_sums_fresh = false;
};

// C (M,N) = A·B + beta * C with C row-major (cs_c == 1), plus the extras in `fusion`. Same determinism and
// threading as gemm(); the product's bits equal gemm(..., alpha = 1, ...)'s.
void sgemm_fused(int64_t M, int64_t N, int64_t K, const float* A, int64_t rs_a, int64_t cs_a, const float* B,
                 int64_t rs_b, int64_t cs_b, float beta, float* C, int64_t rs_c,
                 const GemmFusion<float>& fusion);
void dgemm_fused(int64_t M, int64_t N, int64_t K, const double* A, int64_t rs_a, int64_t cs_a,
                 const double* B, int64_t rs_b, int64_t cs_b, double beta, double* C, int64_t rs_c,
                 const GemmFusion<double>& fusion);

template <class T>
void gemm_fused(int64_t M, int64_t N, int64_t K, const T* A, int64_t rs_a, int64_t cs_a, const T* B,
                int64_t rs_b, int64_t cs_b, std::type_identity_t<T> beta, T* C, int64_t rs_c,
                const GemmFusion<T>& fusion) {
  static_assert(std::is_same_v<T, float> || std::is_same_v<T, double>, "gemm supports float and double");
  if constexpr (std::is_same_v<T, float>) {
    sgemm_fused(M, N, K, A, rs_a, cs_a, B, rs_b, cs_b, beta, C, rs_c, fusion);
  } else {
    dgemm_fused(M, N, K, A, rs_a, cs_a, B, rs_b, cs_b, beta, C, rs_c, fusion);
  }
}

template <class T>
void gemm_batched(int64_t batch, int64_t M, int64_t N, int64_t K, std::type_identity_t<T> alpha, const T* A,
                  int64_t rs_a, int64_t cs_a, int64_t stride_a, const T* B, int64_t rs_b, int64_t cs_b,
                  int64_t stride_b, std::type_identity_t<T> beta, T* C, int64_t rs_c, int64_t cs_c,
                  int64_t stride_c) {
  static_assert(std::is_same_v<T, float> || std::is_same_v<T, double>, "gemm supports float and double");
  if constexpr (std::is_same_v<T, float>) {
    sgemm_batched(batch, M, N, K, alpha, A, rs_a, cs_a, stride_a, B, rs_b, cs_b, stride_b, beta, C, rs_c,
                  cs_c, stride_c);
  } else {
    dgemm_batched(batch, M, N, K, alpha, A, rs_a, cs_a, stride_a, B, rs_b, cs_b, stride_b, beta, C, rs_c,
                  cs_c, stride_c);
  }
}

}  // namespace wm::gemm
