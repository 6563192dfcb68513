// AVX-512 GEMM back end: GotoBLAS/BLIS-style blocking, packing and register-blocked micro-kernels.
//
// Loop nest for C (M,N) = alpha * A (M,K) · B (K,N) + beta * C (see gemm_serial):
//
//   for jc in N step NC                      B block (KC,NC) is packed once per (jc,pc); lives in L2/L3
//     for pc in K step KC
//       pack B[pc:pc+KC, jc:jc+NC] -> Bp     NR-wide micro-panels, k-major
//       for ic in M step MC                  A block (MC,KC) lives in L2
//         pack A[ic:ic+MC, pc:pc+KC] -> Ap   MR-tall micro-panels, k-major (row-major fp32 A is read in
//                                            place instead, see a_mode_of)
//         for jr in NC step NR               B micro-panel (KC,NR) stays in L1/L2 across the ir loop
//           for ir in MC step MR             A micro-panel streams from L2
//             micro_kernel: C[ir:ir+MR, jr:jr+NR] (+)= Ap_ir · Bp_jr   (MR x NR tile held in registers)
//
// The micro-kernel keeps an MR x NR = 14 x 32 fp32 tile (14 x 16 for fp64) in 28 zmm accumulators; per k it
// loads two B vectors and broadcasts 14 A scalars from the packed panel (vbroadcastss from memory is a pure
// load-port op), i.e. 28 FMAs against 16 loads. Zen 5 issues two 512-bit FMAs per cycle with a 4-cycle
// latency, so 28 independent accumulators saturate both pipes (measured: ~96% of peak with L1-resident
// panels). The remaining 4 registers hold the two B vectors and the broadcast.
//
// Threads split C into disjoint rectangles on micro-tile boundaries and each runs the loop nest above on
// its rectangle with its own packing buffers (see gemm_avx512 at the end for why nothing is shared). The
// summation order of every C element is fixed by the K blocking, which depends only on K, so results are
// bitwise identical for any thread count and any run.
#include "core/gemm_internal.h"

#ifdef __AVX512F__

#include <immintrin.h>
#include <omp.h>

#if defined(__linux__)
#include <sys/mman.h>
#endif

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdlib>
#include <new>
#include <type_traits>
#include <utility>

// GCC 12's AVX-512 headers trip -Wmaybe-uninitialized on the self-initialized _mm512_undefined_ps()
// placeholder inside the unpack/shuffle intrinsics; the warning is spurious.
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#endif

namespace wm::gemm::detail {

namespace {

inline int64_t ceil_div(int64_t a, int64_t b) { return (a + b - 1) / b; }
inline int64_t round_up(int64_t a, int64_t b) { return ceil_div(a, b) * b; }

// ---------------------------------------------------------------------------------------------------------
// Thin SIMD wrappers so the kernels and packing routines are written once for float and double.

template <class T>
struct Simd;

template <>
struct Simd<float> {
  using Reg = __m512;
  using Mask = __mmask16;
  static constexpr int kLanes = 16;
  static Reg zero() { return _mm512_setzero_ps(); }
  static Reg set1(float x) { return _mm512_set1_ps(x); }
  static Reg load(const float* p) { return _mm512_load_ps(p); }
  static Reg loadu(const float* p) { return _mm512_loadu_ps(p); }
  static Reg maskz_loadu(Mask m, const float* p) { return _mm512_maskz_loadu_ps(m, p); }
  static void store(float* p, Reg v) { _mm512_store_ps(p, v); }
  static void storeu(float* p, Reg v) { _mm512_storeu_ps(p, v); }
  static void mask_storeu(float* p, Mask m, Reg v) { _mm512_mask_storeu_ps(p, m, v); }
  static Reg fmadd(Reg a, Reg b, Reg c) { return _mm512_fmadd_ps(a, b, c); }
  static Reg mul(Reg a, Reg b) { return _mm512_mul_ps(a, b); }
  static Reg add(Reg a, Reg b) { return _mm512_add_ps(a, b); }
};

template <>
struct Simd<double> {
  using Reg = __m512d;
  using Mask = __mmask8;
  static constexpr int kLanes = 8;
  static Reg zero() { return _mm512_setzero_pd(); }
  static Reg set1(double x) { return _mm512_set1_pd(x); }
  static Reg load(const double* p) { return _mm512_load_pd(p); }
  static Reg loadu(const double* p) { return _mm512_loadu_pd(p); }
  static Reg maskz_loadu(Mask m, const double* p) { return _mm512_maskz_loadu_pd(m, p); }
  static void store(double* p, Reg v) { _mm512_store_pd(p, v); }
  static void storeu(double* p, Reg v) { _mm512_storeu_pd(p, v); }
  static void mask_storeu(double* p, Mask m, Reg v) { _mm512_mask_storeu_pd(p, m, v); }
  static Reg fmadd(Reg a, Reg b, Reg c) { return _mm512_fmadd_pd(a, b, c); }
  static Reg mul(Reg a, Reg b) { return _mm512_mul_pd(a, b); }
  static Reg add(Reg a, Reg b) { return _mm512_add_pd(a, b); }
};

// Mask selecting the first n lanes (n clamped to [0, kLanes]).
template <class T>
typename Simd<T>::Mask first_lanes(int64_t n) {
  constexpr int L = Simd<T>::kLanes;
  if (n >= L) return typename Simd<T>::Mask(~0u);
  if (n <= 0) return 0;
  return typename Simd<T>::Mask((1u << n) - 1);
}

// ---------------------------------------------------------------------------------------------------------
// Blocking parameters.

template <class T>
struct Params {
  static constexpr int kMR = 14;                     // rows of the register tile
  static constexpr int kMRPack = 16;                 // packed A stride per k (64-byte rows for fp32)
  static constexpr int kNV = 2;                      // vectors per tile row
  static constexpr int kNR = kNV * Simd<T>::kLanes;  // columns of the register tile
  // KC: a larger KC means fewer passes over C. At KC = 512 the fp32 B micro-panel (KC,NR) is 64 KB, more
  //     than the 48 KB L1D, but the kernel needs only ~14 B/cycle from L2 and KC = 512 measured 2-4% faster
  //     than 256/384 on the transformer shapes (K = 512 in one block instead of two).
  // MC: the packed A block (MC,KC), 516 KB at most for fp32, sits in the 1 MB L2 and is reused by every
  //     B micro-panel of the block.
  // NC: bounds the packed B block (KC,NC) (8 MB for fp32), walked once per A block from L2/L3.
  static constexpr int64_t kKC = std::is_same_v<T, float> ? 512 : 256;
  static constexpr int64_t kMC = kMR * (std::is_same_v<T, float> ? 18 : 12);
  static constexpr int64_t kNC = std::is_same_v<T, float> ? 4096 : 2048;
};

struct Blocking {
  int64_t mc, kc, nc;
};

// Splits each dimension into equal-sized blocks no larger than the maximum, so that e.g. K = 704 becomes
// 2 x 352 instead of 512 + 192 and M = 704 does not end in a sliver of an MC block. The K blocking depends
// only on K, which keeps the summation order (and thus the result) independent of the thread count.
template <class T>
Blocking choose_blocking(int64_t M, int64_t N, int64_t K) {
  using P = Params<T>;
  auto balance = [](int64_t n, int64_t max_block, int64_t quantum) {
    int64_t blocks = ceil_div(n, max_block);
    return std::min(round_up(ceil_div(n, blocks), quantum), round_up(max_block, quantum));
  };
  return Blocking{balance(M, P::kMC, P::kMR), balance(K, P::kKC, 8), balance(N, P::kNC, P::kNR)};
}

// ---------------------------------------------------------------------------------------------------------
// Packing buffers: one grow-only workspace per thread, never freed between calls. Allocation (and, worse,
// first-touch page faults, which are very expensive on VMs) happens only when a call needs more space than
// any previous one on this thread.

class Workspace {
 public:
  ~Workspace() { std::free(ptr_); }
  void* get(size_t bytes) {
    if (bytes <= size_) return ptr_;
    std::free(ptr_);
    ptr_ = nullptr;
    size_ = 0;
    // Large buffers are 2 MB aligned and advised as transparent huge pages: far fewer page faults on first
    // touch and fewer TLB misses while the kernels stream through the packed panels.
    constexpr size_t kHuge = size_t(2) << 20;
    size_t align = bytes >= kHuge / 2 ? kHuge : 64;
    size_t size = size_t(round_up(int64_t(bytes), int64_t(align)));
    ptr_ = std::aligned_alloc(align, size);
    if (ptr_ == nullptr) throw std::bad_alloc();
#if defined(__linux__) && defined(MADV_HUGEPAGE)
    if (align == kHuge) madvise(ptr_, size, MADV_HUGEPAGE);
#endif
    size_ = size;
    return ptr_;
  }

 private:
  void* ptr_ = nullptr;
  size_t size_ = 0;
};

thread_local Workspace tls_workspace;

// ---------------------------------------------------------------------------------------------------------
// In-register 16x16 fp32 transpose: on return r[j] holds what was column j (lane i = old r[i] lane j).

inline void transpose16x16(__m512 r[16]) {
  __m512 t[16];
  // Stage 1: interleave pairs of rows (32-bit granularity).
  for (int i = 0; i < 16; i += 2) {
    t[i] = _mm512_unpacklo_ps(r[i], r[i + 1]);
    t[i + 1] = _mm512_unpackhi_ps(r[i], r[i + 1]);
  }
  // Stage 2: interleave 64-bit pairs; r[4q+c] now holds element 4l+c of rows 4q..4q+3 in 128-bit lane l.
  for (int q = 0; q < 4; ++q) {
    __m512d a = _mm512_castps_pd(t[4 * q]), b = _mm512_castps_pd(t[4 * q + 1]);
    __m512d c = _mm512_castps_pd(t[4 * q + 2]), d = _mm512_castps_pd(t[4 * q + 3]);
    r[4 * q + 0] = _mm512_castpd_ps(_mm512_unpacklo_pd(a, c));
    r[4 * q + 1] = _mm512_castpd_ps(_mm512_unpackhi_pd(a, c));
    r[4 * q + 2] = _mm512_castpd_ps(_mm512_unpacklo_pd(b, d));
    r[4 * q + 3] = _mm512_castpd_ps(_mm512_unpackhi_pd(b, d));
  }
  // Stages 3 and 4: shuffle 128-bit lanes across row groups.
  for (int c = 0; c < 4; ++c) {
    t[c] = _mm512_shuffle_f32x4(r[c], r[4 + c], 0x88);           // elements c, c+8 of rows 0..7
    t[4 + c] = _mm512_shuffle_f32x4(r[c], r[4 + c], 0xdd);       // elements c+4, c+12 of rows 0..7
    t[8 + c] = _mm512_shuffle_f32x4(r[8 + c], r[12 + c], 0x88);  // elements c, c+8 of rows 8..15
    t[12 + c] = _mm512_shuffle_f32x4(r[8 + c], r[12 + c], 0xdd);
  }
  for (int c = 0; c < 8; ++c) {
    r[c] = _mm512_shuffle_f32x4(t[c], t[8 + c], 0x88);      // column c
    r[c + 8] = _mm512_shuffle_f32x4(t[c], t[8 + c], 0xdd);  // column c + 8
  }
}

// ---------------------------------------------------------------------------------------------------------
// Packing. A micro-panel: Ap[k*kMRPack + i] = A(i,k) for i < mr, zero for mr <= i < kMRPack.
// B micro-panel: Bp[k*kNR + j] = B(k,j) for j < nr, zero for nr <= j < kNR. Zero padding lets the
// micro-kernel run full-width on edge tiles without reading garbage into the accumulators.

// A (mr,kc) with element strides (rs_a, cs_a) -> Ap (kc, kMRPack).
template <class T>
void pack_A_panel(T* __restrict dst, const T* __restrict a, int mr, int64_t kc, int64_t rs_a, int64_t cs_a) {
  using S = Simd<T>;
  using P = Params<T>;
  constexpr int L = S::kLanes;
  constexpr int kVecs = P::kMRPack / L;
  if (rs_a == 1) {
    // Column-major A: the mr entries of each k are contiguous; one masked load and store per vector.
    typename S::Mask m[kVecs];
    for (int v = 0; v < kVecs; ++v) m[v] = first_lanes<T>(mr - v * L);
    for (int64_t k = 0; k < kc; ++k) {
      for (int v = 0; v < kVecs; ++v)
        S::store(dst + k * P::kMRPack + v * L, S::maskz_loadu(m[v], a + k * cs_a + v * L));
    }
    return;
  }
  if constexpr (std::is_same_v<T, float>) {
    if (cs_a == 1) {
      // Row-major A: each row is contiguous along k; transpose 16 (rows) x 16 (k) blocks in registers.
      for (int64_t k0 = 0; k0 < kc; k0 += 16) {
        int64_t kn = std::min<int64_t>(16, kc - k0);
        __mmask16 km = first_lanes<float>(kn);
        __m512 r[16];
        for (int i = 0; i < 16; ++i) {
          r[i] = i < mr ? _mm512_maskz_loadu_ps(km, a + i * rs_a + k0) : _mm512_setzero_ps();
        }
        transpose16x16(r);
        for (int64_t kk = 0; kk < kn; ++kk) _mm512_store_ps(dst + (k0 + kk) * P::kMRPack, r[kk]);
      }
      return;
    }
  }
  // Generic strides (and row-major fp64, rare enough not to need its own transpose): scalar gather.
  for (int64_t k = 0; k < kc; ++k) {
    T* d = dst + k * P::kMRPack;
    for (int i = 0; i < P::kMRPack; ++i) d[i] = i < mr ? a[i * rs_a + k * cs_a] : T(0);
  }
}

// B (kc,nr) with element strides (rs_b, cs_b) -> Bp (kc, kNR).
template <class T>
void pack_B_panel(T* __restrict dst, const T* __restrict b, int nr, int64_t kc, int64_t rs_b, int64_t cs_b) {
  using S = Simd<T>;
  using P = Params<T>;
  constexpr int L = S::kLanes;
  if (cs_b == 1) {
    // Row-major B: each k row of the panel is contiguous.
    typename S::Mask m[P::kNV];
    for (int v = 0; v < P::kNV; ++v) m[v] = first_lanes<T>(nr - v * L);
    for (int64_t k = 0; k < kc; ++k) {
      for (int v = 0; v < P::kNV; ++v)
        S::store(dst + k * P::kNR + v * L, S::maskz_loadu(m[v], b + k * rs_b + v * L));
    }
    return;
  }
  if constexpr (std::is_same_v<T, float>) {
    if (rs_b == 1) {
      // Column-major B: each column is contiguous along k; transpose 16 (columns) x 16 (k) blocks.
      for (int64_t k0 = 0; k0 < kc; k0 += 16) {
        int64_t kn = std::min<int64_t>(16, kc - k0);
        __mmask16 km = first_lanes<float>(kn);
        for (int h = 0; h < P::kNV; ++h) {
          if (h * 16 >= nr) {  // all-padding half: nothing to transpose
            for (int64_t kk = 0; kk < kn; ++kk)
              _mm512_store_ps(dst + (k0 + kk) * P::kNR + h * 16, _mm512_setzero_ps());
            continue;
          }
          __m512 r[16];
          for (int j = 0; j < 16; ++j) {
            int col = h * 16 + j;
            r[j] = col < nr ? _mm512_maskz_loadu_ps(km, b + col * cs_b + k0) : _mm512_setzero_ps();
          }
          transpose16x16(r);
          for (int64_t kk = 0; kk < kn; ++kk) _mm512_store_ps(dst + (k0 + kk) * P::kNR + h * 16, r[kk]);
        }
      }
      return;
    }
  }
  for (int64_t k = 0; k < kc; ++k) {
    T* d = dst + k * P::kNR;
    for (int j = 0; j < P::kNR; ++j) d[j] = j < nr ? b[k * rs_b + j * cs_b] : T(0);
  }
}

// A block (mc,kc) at `a` -> ceil(mc/kMR) consecutive A micro-panels.
template <class T>
void pack_A_block(T* ap, const T* a, int64_t mc, int64_t kc, int64_t rs_a, int64_t cs_a) {
  using P = Params<T>;
  for (int64_t p = 0; p * P::kMR < mc; ++p) {
    const int mr = int(std::min<int64_t>(P::kMR, mc - p * P::kMR));
    pack_A_panel(ap + p * kc * P::kMRPack, a + p * P::kMR * rs_a, mr, kc, rs_a, cs_a);
  }
}

// sums[i] += sum over k of A(i,k) for the mc rows of a packed A block (kc, k ascending, one add per k: the
// order of a plain loop, so a bias gradient computed here equals the column-sum loop it replaces bit for
// bit). The panels were just packed and are still in L1/L2.
template <class T>
void add_packed_row_sums(const T* ap, int64_t mc, int64_t kc, T* sums) {
  using S = Simd<T>;
  using P = Params<T>;
  constexpr int L = S::kLanes;
  constexpr int kVecs = P::kMRPack / L;
  for (int64_t p = 0; p * P::kMR < mc; ++p) {
    const int mr = int(std::min<int64_t>(P::kMR, mc - p * P::kMR));
    const T* panel = ap + p * kc * P::kMRPack;
    T* out = sums + p * P::kMR;
    typename S::Mask m[kVecs];
    typename S::Reg acc[kVecs];
    for (int v = 0; v < kVecs; ++v) {
      m[v] = first_lanes<T>(mr - v * L);
      acc[v] = S::maskz_loadu(m[v], out + v * L);
    }
    for (int64_t k = 0; k < kc; ++k) {
      for (int v = 0; v < kVecs; ++v) acc[v] = S::add(acc[v], S::load(panel + k * P::kMRPack + v * L));
    }
    for (int v = 0; v < kVecs; ++v) S::mask_storeu(out + v * L, m[v], acc[v]);
  }
}

// B block (kc,nc) at `b` -> ceil(nc/kNR) consecutive B micro-panels.
template <class T>
void pack_B_block(T* bp, const T* b, int64_t kc, int64_t nc, int64_t rs_b, int64_t cs_b) {
  using P = Params<T>;
  for (int64_t p = 0; p * P::kNR < nc; ++p) {
    const int nr = int(std::min<int64_t>(P::kNR, nc - p * P::kNR));
    pack_B_panel(bp + p * kc * P::kNR, b + p * P::kNR * cs_b, nr, kc, rs_b, cs_b);
  }
}

// ---------------------------------------------------------------------------------------------------------
// Micro-kernel. C tile (MR, nr) = alpha * Ap·Bp + beta * C, with beta == 0 meaning C is not read.
//   Ap: packed A micro-panel (kc, kMRPack), rows >= MR ignored.
//   Bp: packed B micro-panel (kc, kNR), only the first NV vectors are used; nr <= NV * kLanes.
//   C(i,j) = c[i*rs_c + j*cs_c]; cs_c == 1 is the vector fast path.
// MR < kMR and NV < kNV are the edge variants; each C element is accumulated in the same order (k
// ascending, one FMA per k) in every variant, so edge tiles round exactly like interior ones.

// How the micro-kernel reads A. Packed: from a packed micro-panel. Row-major: in place, A(i,k) = a[i*sa + k]
// (its transposing pack would cost more than the broadcasts from 14 row streams do). Column-major: in place,
// A(i,k) = a[i + k*sa] (the 14 values of one k are adjacent, so this reads less than the pack would write).
enum AMode : int { kPackedA = 0, kRowMajorA = 1, kColMajorA = 2 };

template <class T, int MR, int NV, int kA>
void micro_kernel(int64_t kc, const T* __restrict a, int64_t sa, const T* __restrict b, T alpha, T beta,
                  T* __restrict c, int64_t rs_c, int64_t cs_c, int nr) {
  using S = Simd<T>;
  using P = Params<T>;
  using Reg = typename S::Reg;
  constexpr int L = S::kLanes;

  // kc >= 1 always (K == 0 never reaches the kernels); telling the compiler lets it keep the accumulators in
  // registers from the start instead of materializing a zero tile on the stack for the empty-loop case.
  if (kc < 1) __builtin_unreachable();
  Reg acc[MR][NV];
#pragma GCC unroll 16
  for (int i = 0; i < MR; ++i) {
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) acc[i][v] = S::zero();
  }
  // Pull the C tile towards L1 while the k loop runs (it is read or written right after).
  for (int i = 0; i < MR; ++i) {
    _mm_prefetch(reinterpret_cast<const char*>(c + i * rs_c), _MM_HINT_T0);
    _mm_prefetch(reinterpret_cast<const char*>(c + i * rs_c + (nr - 1) * cs_c), _MM_HINT_T0);
  }

#pragma GCC unroll 4
  for (int64_t k = 0; k < kc; ++k) {
    Reg bv[NV];
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) bv[v] = S::load(b + v * L);
#pragma GCC unroll 16
    for (int i = 0; i < MR; ++i) {
      Reg ai = S::set1(kA == kRowMajorA ? a[i * sa] : a[i]);
#pragma GCC unroll 4
      for (int v = 0; v < NV; ++v) acc[i][v] = S::fmadd(ai, bv[v], acc[i][v]);
    }
    a += kA == kPackedA ? P::kMRPack : kA == kRowMajorA ? 1 : sa;
    b += P::kNR;
  }

  const Reg valpha = S::set1(alpha);
  if (cs_c == 1) {
    typename S::Mask m[NV];
    for (int v = 0; v < NV; ++v) m[v] = first_lanes<T>(nr - v * L);
    const bool full = nr == NV * L;
    if (beta == T(0)) {
#pragma GCC unroll 16
      for (int i = 0; i < MR; ++i) {
        T* ci = c + i * rs_c;
#pragma GCC unroll 4
        for (int v = 0; v < NV; ++v) {
          Reg r = S::mul(valpha, acc[i][v]);
          if (full) {
            S::storeu(ci + v * L, r);
          } else {
            S::mask_storeu(ci + v * L, m[v], r);
          }
        }
      }
    } else {
      const Reg vbeta = S::set1(beta);
#pragma GCC unroll 16
      for (int i = 0; i < MR; ++i) {
        T* ci = c + i * rs_c;
#pragma GCC unroll 4
        for (int v = 0; v < NV; ++v) {
          Reg r = S::mul(valpha, acc[i][v]);
          if (full) {
            S::storeu(ci + v * L, S::fmadd(vbeta, S::loadu(ci + v * L), r));
          } else {
            S::mask_storeu(ci + v * L, m[v], S::fmadd(vbeta, S::maskz_loadu(m[v], ci + v * L), r));
          }
        }
      }
    }
    return;
  }

  // General C strides: spill the tile and update element by element with the same arithmetic
  // (alpha*acc, then one fused multiply-add with beta) as the vector path.
  alignas(64) T tile[MR][NV * L];
  for (int i = 0; i < MR; ++i) {
    for (int v = 0; v < NV; ++v) S::store(&tile[i][v * L], S::mul(valpha, acc[i][v]));
  }
  for (int i = 0; i < MR; ++i) {
    for (int j = 0; j < nr; ++j) {
      T& cij = c[i * rs_c + j * cs_c];
      cij = beta == T(0) ? tile[i][j] : std::fma(beta, cij, tile[i][j]);
    }
  }
}

template <class T>
using KernelFn = void (*)(int64_t, const T*, int64_t, const T*, T, T, T*, int64_t, int64_t, int);

// kernel_table<T, A>[mr - 1][nv - 1] computes an (mr, <= nv * kLanes) tile reading A in mode A.
template <class T, int A, size_t... I>
constexpr std::array<std::array<KernelFn<T>, 2>, sizeof...(I)> make_kernel_table(std::index_sequence<I...>) {
  static_assert(Params<T>::kNV == 2);
  return {{{&micro_kernel<T, int(I) + 1, 1, A>, &micro_kernel<T, int(I) + 1, 2, A>}...}};
}

template <class T, int A>
constexpr auto kernel_table = make_kernel_table<T, A>(std::make_index_sequence<Params<T>::kMR>{});

// ---------------------------------------------------------------------------------------------------------
// Macro-kernel: C block (mc, nc) (+)= alpha * Ap·Bp over the packed blocks.
//   Ap: packed A block, ceil(mc/kMR) micro-panels of (kc, kMRPack).
//   Bp: packed B block, ceil(nc/kNR) micro-panels of (kc, kNR).
// jr outside ir: one B micro-panel stays in L1 while all A micro-panels of the block stream past it.

// a_mode kPackedA: ap is the packed A block. Otherwise ap is A itself at the block's first element, with
// stride sa as micro_kernel reads it.
template <class T>
void macro_kernel(const T* ap, AMode a_mode, int64_t sa, const T* bp, int64_t mc, int64_t nc, int64_t kc,
                  T alpha, T beta, T* c, int64_t rs_c, int64_t cs_c) {
  using P = Params<T>;
  constexpr int L = Simd<T>::kLanes;
  for (int64_t jr = 0; jr * P::kNR < nc; ++jr) {
    const int nr = int(std::min<int64_t>(P::kNR, nc - jr * P::kNR));
    const int nv = nr > L ? 2 : 1;
    const T* b = bp + jr * kc * P::kNR;
    for (int64_t ir = 0; ir * P::kMR < mc; ++ir) {
      const int mr = int(std::min<int64_t>(P::kMR, mc - ir * P::kMR));
      T* tile = c + ir * P::kMR * rs_c + jr * P::kNR * cs_c;
      if (a_mode == kRowMajorA) {
        kernel_table<T, kRowMajorA>[mr - 1][nv - 1](kc, ap + ir * P::kMR * sa, sa, b, alpha, beta, tile, rs_c,
                                                    cs_c, nr);
      } else if (a_mode == kColMajorA) {
        kernel_table<T, kColMajorA>[mr - 1][nv - 1](kc, ap + ir * P::kMR, sa, b, alpha, beta, tile, rs_c,
                                                    cs_c, nr);
      } else {
        kernel_table<T, kPackedA>[mr - 1][nv - 1](kc, ap + ir * kc * P::kMRPack, 0, b, alpha, beta, tile,
                                                  rs_c, cs_c, nr);
      }
    }
  }
}

// Row-major fp32 A is read in place (see micro_kernel) instead of packed: 3-8 % faster on the Transformer's
// products, 20-30 % on attention's small batched ones; so is column-major fp32 A (the weight-gradient
// products gᵀ·x, whose A the pack would only copy). Not when the stride between the 14 rows (row-major) or
// the kc columns (column-major) is a multiple of 4 KB: their lines then fall into one L1 set (64 sets of 64
// B) and evict each other (1024³ ran 40 % slower). Row sums of a row-major A are taken while packing, so the
// threads that sum pack as before; those of a column-major A are vector sums over k (either way the
// product's bits are the same).
template <class T>
AMode a_mode_of(const Problem<T>& p) {
  if (!std::is_same_v<T, float>) return kPackedA;
  auto aliasing = [](int64_t stride) { return (stride * int64_t(sizeof(T))) % 4096 == 0; };
  if (p.cs_a == 1 && p.rs_a > 0 && !aliasing(p.rs_a) && p.a_row_sums == nullptr) return kRowMajorA;
  if (p.rs_a == 1 && p.cs_a > 1 && !aliasing(p.cs_a)) return kColMajorA;
  return kPackedA;
}

// sums[i] += A(i,k) for k in [0, kc) in k order, i < mc, for a column-major A block read in place (a(i,k) at
// a[i + k*cs]): the same additions in the same order as add_packed_row_sums.
template <class T>
void add_col_major_row_sums(const T* a, int64_t cs, int64_t mc, int64_t kc, T* sums) {
  using S = Simd<T>;
  constexpr int L = S::kLanes;
  for (int64_t i0 = 0; i0 < mc; i0 += L) {
    const typename S::Mask m = first_lanes<T>(int(std::min<int64_t>(L, mc - i0)));
    typename S::Reg acc = S::maskz_loadu(m, sums + i0);
    for (int64_t k = 0; k < kc; ++k) acc = S::add(acc, S::maskz_loadu(m, a + k * cs + i0));
    S::mask_storeu(sums + i0, m, acc);
  }
}

// ---------------------------------------------------------------------------------------------------------
// The blocked loop nest on the calling thread, with its own packing buffers. `kc` is passed in rather than
// derived from the (sub-)problem so that every thread of a split problem uses the K blocking of the whole
// problem (the only blocking that affects the summation order).

template <class T>
void gemm_serial(const Problem<T>& p, int64_t kc_block) {
  using P = Params<T>;
  const Blocking bl = choose_blocking<T>(p.M, p.N, p.K);
  const int64_t nc_max = std::min(bl.nc, round_up(p.N, P::kNR));
  const int64_t b_elems = round_up(kc_block * nc_max, 64);
  const int64_t a_elems = round_up(kc_block * ceil_div(bl.mc, P::kMR) * P::kMRPack, 64);
  T* bp = static_cast<T*>(tls_workspace.get(sizeof(T) * size_t(b_elems + a_elems)));
  T* ap = bp + b_elems;
  if (p.a_row_sums && p.a_row_sums_fresh) std::fill(p.a_row_sums, p.a_row_sums + p.M, T(0));
  const AMode a_mode = a_mode_of(p);

  for (int64_t jc = 0; jc < p.N; jc += bl.nc) {
    const int64_t nc = std::min(bl.nc, p.N - jc);
    for (int64_t pc = 0; pc < p.K; pc += kc_block) {
      const int64_t kc = std::min(kc_block, p.K - pc);
      // beta applies once; later K blocks accumulate onto the partial result already in C.
      const T beta = pc == 0 ? p.beta : T(1);
      pack_B_block(bp, p.B + pc * p.rs_b + jc * p.cs_b, kc, nc, p.rs_b, p.cs_b);
      for (int64_t ic = 0; ic < p.M; ic += bl.mc) {
        const int64_t mc = std::min(bl.mc, p.M - ic);
        const T* a_block = p.A + ic * p.rs_a + pc * p.cs_a;
        // A's rows are summed in the first jc block only (a packed A is packed again for every one).
        if (a_mode == kPackedA) {
          pack_A_block(ap, a_block, mc, kc, p.rs_a, p.cs_a);
          if (p.a_row_sums && jc == 0) add_packed_row_sums(ap, mc, kc, p.a_row_sums + ic);
        } else if (a_mode == kColMajorA && p.a_row_sums && jc == 0) {
          add_col_major_row_sums(a_block, p.cs_a, mc, kc, p.a_row_sums + ic);
        }
        macro_kernel(a_mode == kPackedA ? ap : a_block, a_mode, a_mode == kRowMajorA ? p.rs_a : p.cs_a, bp,
                     mc, nc, kc, p.alpha, beta, p.C + ic * p.rs_c + jc * p.cs_c, p.rs_c, p.cs_c);
      }
    }
  }
}

// ---------------------------------------------------------------------------------------------------------
// Multi-threading: C is cut into a tm x tn grid of rectangles on micro-tile boundaries and every thread runs
// gemm_serial on its own rectangle with its own packing buffers. Nothing packed is shared between cores:
// on these VMs a cache line written by one core and read by the other costs ~200 ns, and sharing packed
// panels (BLIS-style) measured 25% slower than re-packing the shared operand on each core. The price is
// that each thread packs the whole A (tn > 1) or B (tm > 1) panel range it needs, so the grid is chosen
// by a cost model of micro-kernel time plus packing time.

// Cost of packing one element, in cycles (measured on Zen 5 with L2/L3-resident sources): contiguous packs
// are a masked copy, transposing ones spend 64 shuffles per 16x16 block, generic strides go element-wise.
template <class T>
double pack_cost(int64_t rs, int64_t cs, bool is_a) {
  const bool contiguous = is_a ? rs == 1 : cs == 1;
  const bool transposing = is_a ? cs == 1 : rs == 1;
  if (contiguous) return is_a ? 0.33 : 0.27;  // an A k-row is 14 of 16 lanes, a B k-row two full vectors
  if (transposing && std::is_same_v<T, float>) return 0.5;
  return 2.0;
}

// Splits n into `parts` ranges on multiples of `quantum`, boundary t at the multiple nearest to n*t/parts.
inline int64_t split_point(int64_t n, int64_t quantum, int t, int parts) {
  if (t >= parts) return n;
  const int64_t q = (n * t / parts + quantum / 2) / quantum * quantum;
  return std::min(q, n);
}

// Micro-kernel work of a range of `n` rows or columns, in full-tile units; a partial tile costs more than
// its share of lanes because the loads and loop overhead do not shrink with it.
inline double tile_work(int64_t n, int64_t tile) {
  const int64_t full = n / tile, rest = n % tile;
  return double(full) + (rest > 0 ? 0.1 + double(rest) / double(tile) : 0.0);
}

struct Grid {
  int tm, tn;
};

template <class T>
Grid choose_grid(const Problem<T>& p, int nt) {
  using P = Params<T>;
  const double ca = a_mode_of(p) != kPackedA ? 0.0 : pack_cost<T>(p.rs_a, p.cs_a, true);
  const double cb = pack_cost<T>(p.rs_b, p.cs_b, false);
  // One micro-tile k-step is kMR * kNV vector FMAs at two per cycle.
  constexpr double kTileStep = P::kMR * P::kNV / 2.0;
  Grid best{nt, 1};
  double best_cost = 1e300;
  for (int tm = 1; tm <= nt; ++tm) {
    if (nt % tm != 0) continue;
    const int tn = nt / tm;
    double worst = 0;
    for (int i = 0; i < tm; ++i) {
      const int64_t rows = split_point(p.M, P::kMR, i + 1, tm) - split_point(p.M, P::kMR, i, tm);
      for (int j = 0; j < tn; ++j) {
        const int64_t cols = split_point(p.N, P::kNR, j + 1, tn) - split_point(p.N, P::kNR, j, tn);
        const double compute = tile_work(rows, P::kMR) * tile_work(cols, P::kNR) * double(p.K) * kTileStep;
        const double pack = (double(rows) * ca + double(cols) * cb) * double(p.K);
        worst = std::max(worst, compute + pack);
      }
    }
    if (worst < best_cost) best_cost = worst, best = Grid{tm, tn};
  }
  return best;
}

}  // namespace

template <class T>
void gemm_avx512(const Problem<T>& p, int threads) {
  using P = Params<T>;
  const int64_t kc = choose_blocking<T>(p.M, p.N, p.K).kc;
  if (threads <= 1) {
    gemm_serial(p, kc);
    return;
  }
#pragma omp parallel num_threads(threads)
  {
    const int nt = omp_get_num_threads(), tid = omp_get_thread_num();
    const Grid g = choose_grid(p, nt);
    const int ti = tid / g.tn, tj = tid % g.tn;
    const int64_t i0 = split_point(p.M, P::kMR, ti, g.tm), i1 = split_point(p.M, P::kMR, ti + 1, g.tm);
    const int64_t j0 = split_point(p.N, P::kNR, tj, g.tn), j1 = split_point(p.N, P::kNR, tj + 1, g.tn);
    if (i0 < i1 && j0 < j1) {
      Problem<T> sub = p;
      sub.M = i1 - i0;
      sub.N = j1 - j0;
      sub.A = p.A + i0 * p.rs_a;
      sub.B = p.B + j0 * p.cs_b;
      sub.C = p.C + i0 * p.rs_c + j0 * p.cs_c;
      // Rows of A are summed by the threads of the first column of the grid only, once each.
      sub.a_row_sums = p.a_row_sums && j0 == 0 ? p.a_row_sums + i0 : nullptr;
      gemm_serial(sub, kc);
    }
  }
}

template void gemm_avx512<float>(const Problem<float>&, int);
template void gemm_avx512<double>(const Problem<double>&, int);

}  // namespace wm::gemm::detail

#endif  // __AVX512F__
