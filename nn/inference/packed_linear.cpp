#include "nn/inference/packed_linear.h"

#include <omp.h>

#include <algorithm>
#include <array>
#include <cstdint>
#include <utility>

#include "core/simd_math.h"

#if defined(__AVX512F__)
#include <immintrin.h>
#endif

namespace wm::nn::inference {

namespace {

constexpr int P = PackedLinear::kPanel;
// How far ahead (in k steps of one panel, 128 bytes each) the tile asks for its weights. With 1–14 rows the
// tile uses each weight only a few times, so the weights stream from DRAM at about the rate the FMAs
// consume them and the hardware prefetcher alone leaves the loads waiting. 64 steps (8 KB) ahead was the
// best of the distances tried (BENCHMARKS, runtime section, has the A/B runs).
// Past a panel's end it fetches the next panel, which follows in memory; a prefetch never faults.
constexpr int64_t kPrefetchSteps = 64;

#if defined(__AVX512F__)
// y (MR, nr) = x (MR, K) · panel (K, 32) + bias, the 14×32 register tile of core/gemm_avx512.cpp without
// packing x: each x(i,k) is broadcast straight from the activation rows.
template <int MR>
void tile(const float* x, int64_t ldx, const float* panel, const float* bias, int64_t K, float* y,
          int64_t ldy, int nr) {
  __m512 acc[MR][2];
  const __m512 b0 = _mm512_loadu_ps(bias), b1 = _mm512_loadu_ps(bias + 16);
  for (int i = 0; i < MR; ++i) acc[i][0] = b0, acc[i][1] = b1;
  for (int64_t k = 0; k < K; ++k) {
    // Integer address arithmetic: the address may lie past the buffer, which a pointer may not.
    const uintptr_t ahead =
        reinterpret_cast<uintptr_t>(panel) + uintptr_t((k + kPrefetchSteps) * P) * sizeof(float);
    _mm_prefetch(reinterpret_cast<const char*>(ahead), _MM_HINT_T0);
    _mm_prefetch(reinterpret_cast<const char*>(ahead + 64), _MM_HINT_T0);
    const __m512 w0 = _mm512_loadu_ps(panel + k * P), w1 = _mm512_loadu_ps(panel + k * P + 16);
    for (int i = 0; i < MR; ++i) {
      const __m512 a = _mm512_set1_ps(x[i * ldx + k]);
      acc[i][0] = _mm512_fmadd_ps(a, w0, acc[i][0]);
      acc[i][1] = _mm512_fmadd_ps(a, w1, acc[i][1]);
    }
  }
  const __mmask16 m0 = nr >= 16 ? __mmask16(0xffff) : __mmask16((1u << nr) - 1);
  const __mmask16 m1 = nr >= 32   ? __mmask16(0xffff)
                       : nr <= 16 ? __mmask16(0)
                                  : __mmask16((1u << (nr - 16)) - 1);
  for (int i = 0; i < MR; ++i) {
    _mm512_mask_storeu_ps(y + i * ldy, m0, acc[i][0]);
    _mm512_mask_storeu_ps(y + i * ldy + 16, m1, acc[i][1]);
  }
}

using TileFn = void (*)(const float*, int64_t, const float*, const float*, int64_t, float*, int64_t, int);
template <int... R>
constexpr std::array<TileFn, sizeof...(R)> tiles(std::integer_sequence<int, R...>) {
  return {&tile<R + 1>...};
}
constexpr auto kTiles = tiles(std::make_integer_sequence<int, PackedLinear::kRows>());
#endif

// Rows [0, M) of one panel.
void panel_rows(const float* x, int64_t M, int64_t ldx, const float* panel, const float* bias, int64_t K,
                float* y, int64_t ldy, int nr) {
#if defined(__AVX512F__)
  for (int64_t r = 0; r < M; r += PackedLinear::kRows) {
    const int rows = int(std::min<int64_t>(PackedLinear::kRows, M - r));
    kTiles[size_t(rows - 1)](x + r * ldx, ldx, panel, bias, K, y + r * ldy, ldy, nr);
  }
#else
  for (int64_t i = 0; i < M; ++i)
    for (int j = 0; j < nr; ++j) {
      float acc = bias[j];
      for (int64_t k = 0; k < K; ++k) acc += x[i * ldx + k] * panel[k * P + j];
      y[i * ldy + j] = acc;
    }
#endif
}

}  // namespace

PackedLinear::PackedLinear(const float* w, bool w_is_out_by_in, const float* bias, int64_t K, int64_t N)
    : K_(K), N_(N) {
  const int64_t panels = (N + P - 1) / P;
  panels_.assign(size_t(panels * K * P), 0.0f);
  bias_.assign(size_t(panels * P), 0.0f);
  for (int64_t n = 0; n < N; ++n) {
    float* dst = panels_.data() + (n / P) * K * P + n % P;
    for (int64_t k = 0; k < K; ++k) dst[k * P] = w_is_out_by_in ? w[n * K + k] : w[k * N + n];
    if (bias) bias_[size_t(n)] = bias[n];
  }
}

void PackedLinear::forward(const float* x, int64_t M, int64_t ldx, float* y, int64_t ldy) const {
  const int64_t panels = (N_ + P - 1) / P;
  // Below ≈ 64k multiply-adds a fork/join costs more than it saves.
  const bool threaded = panels > 1 && M * K_ * N_ >= (int64_t(1) << 16) && !omp_in_parallel();
#pragma omp parallel for schedule(static) if (threaded)
  for (int64_t p = 0; p < panels; ++p) {
    const int nr = int(std::min<int64_t>(P, N_ - p * P));
    panel_rows(x, M, ldx, panels_.data() + p * K_ * P, bias_.data() + p * P, K_, y + p * P, ldy, nr);
  }
}

void PackedLinear::forward_team(const float* x, int64_t M, float* y, bool gelu) const {
  const int64_t panels = (N_ + P - 1) / P;
#pragma omp for schedule(static)
  for (int64_t p = 0; p < panels; ++p) {
    const int nr = int(std::min<int64_t>(P, N_ - p * P));
    panel_rows(x, M, K_, panels_.data() + p * K_ * P, bias_.data() + p * P, K_, y + p * P, N_, nr);
    if (gelu)  // still in cache, and no second pass (and barrier) over the whole output
      for (int64_t r = 0; r < M; ++r) simd::gelu(y + r * N_ + p * P, y + r * N_ + p * P, nr);
  }
}

}  // namespace wm::nn::inference
