// Scaled dot-product attention: forward and backward side by side. Each (b,h) pair is one independent task
// of a few KB (Tq×Tk scores), spread over threads by pairs. Within a pair every product (q kᵀ, P v, and
// the four of the backward) is a small register-blocked kernel: a block of rows keeps its sums in vector
// registers and loads each shared operand row once. kᵀ and vᵀ are transposed into scratch so that score rows
// vectorize over 16 keys. Rows of q/k/v are read in place through their strides when the head dim is
// unit-stride (the usual permuted fused qkv projection), otherwise gathered into per-thread scratch.
// The forward saves the attention probabilities P (B,H,Tq,Tkp), rows zero-padded to whole vectors, so loops
// over keys run over Tkp (a multiple of 16) without remainders.
#include "core/ops/attention.h"

#ifdef __AVX512F__
#include <immintrin.h>
#endif

#include <algorithm>
#include <array>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <type_traits>
#include <utility>
#include <vector>

#include "core/autograd.h"
#include "core/parallel.h"
#include "core/simd_math.h"

// GCC 12's AVX-512 headers trip -W(maybe-)uninitialized on the self-initialized _mm512_undefined_*()
// placeholder inside the shuffle and reduce intrinsics; the warning is spurious.
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic ignored "-Wuninitialized"
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#endif

namespace wm {

namespace {

constexpr int64_t kW = 16;  // keys per score vector (one AVX-512 register of floats)

// Horizontal sum / max of kW = 16 lanes by a log-depth tree. GCC ends `omp simd` reductions with a serial
// chain of scalar adds through the stack, which for short rows costs more than the vector loop itself.
template <class T>
inline T lane_sum(const T* x) {
#ifdef __AVX512F__
  if constexpr (std::is_same_v<T, float>)
    return _mm512_reduce_add_ps(_mm512_loadu_ps(x));
  else
    return _mm512_reduce_add_pd(_mm512_add_pd(_mm512_loadu_pd(x), _mm512_loadu_pd(x + 8)));
#else
  T t[8];
  for (int l = 0; l < 8; ++l) t[l] = x[l] + x[l + 8];
  for (int l = 0; l < 4; ++l) t[l] += t[l + 4];
  return (t[0] + t[2]) + (t[1] + t[3]);
#endif
}

template <class T>
inline T lane_max(const T* x) {
#ifdef __AVX512F__
  if constexpr (std::is_same_v<T, float>)
    return _mm512_reduce_max_ps(_mm512_loadu_ps(x));
  else
    return _mm512_reduce_max_pd(_mm512_max_pd(_mm512_loadu_pd(x), _mm512_loadu_pd(x + 8)));
#else
  T m = x[0];
  for (int l = 1; l < 16; ++l) m = x[l] > m ? x[l] : m;
  return m;
#endif
}

inline int64_t round_up(int64_t n, int64_t m) { return (n + m - 1) / m * m; }

struct Dims {
  int64_t B, H, Tq, Tk, Dh, Dv;
  bool causal;
  double scale;
  int64_t pairs() const { return B * H; }
  int64_t Tkp() const { return round_up(Tk, kW); }  // key count padded to whole score vectors
  // Keys [0, limit(i)) are visible to query i before the padding mask.
  int64_t limit(int64_t i) const { return causal ? std::clamp<int64_t>(i + Tk - Tq + 1, 0, Tk) : Tk; }
  // Queries [first_query(j), Tq) can see key j.
  int64_t first_query(int64_t j) const { return causal ? std::clamp<int64_t>(j - (Tk - Tq), 0, Tq) : 0; }
};

// Per-pair scratch, every buffer starting on a 64-byte boundary.
struct Scratch {
  int64_t q, k, v, bt, keep, s, p, total;
  explicit Scratch(const Dims& d) {
    int64_t off = 0;
    auto take = [&](int64_t n) {
      int64_t at = off;
      off += round_up(std::max<int64_t>(n, 1), kW);
      return at;
    };
    q = take(d.Tq * d.Dh);                      // gathered q rows (Tq,Dh)
    k = take(d.Tk * d.Dh);                      // gathered k rows (Tk,Dh)
    v = take(d.Tk * d.Dv);                      // gathered v rows (Tk,Dv)
    bt = take(std::max(d.Dh, d.Dv) * d.Tkp());  // kᵀ (Dh,Tkp) forward, vᵀ (Dv,Tkp) backward
    keep = take(d.Tkp());                       // 1 for an unpadded key, 0 for padded / past Tk
    s = take(d.Tq * d.Tkp());                   // dP, then dS rows (Tq,Tkp) in the backward
    p = take(d.Tq * d.Tkp());                   // P when the forward does not save it
    total = off;
  }
};

// A (B,H,T,D) operand read through its strides.
template <class T>
struct Operand {
  const T* p;
  int64_t sb, sh, st, sd;
  explicit Operand(const Tensor& t)
      : p(t.data<T>()), sb(t.strides()[0]), sh(t.strides()[1]), st(t.strides()[2]), sd(t.strides()[3]) {}
};

// Rows of one (b,h) slice of an operand: row i starts at p + i·rs and its D values are contiguous.
template <class T>
struct Rows {
  const T* p;
  int64_t rs;
  const T* operator[](int64_t i) const { return p + i * rs; }
};

// Slice (b,h) of `op` with n rows of D values; gathered into `scratch` (n,D) unless already unit-stride.
template <class T>
Rows<T> rows_of(const Operand<T>& op, int64_t b, int64_t h, int64_t n, int64_t D, T* scratch) {
  const T* base = op.p + b * op.sb + h * op.sh;
  if (op.sd == 1 || D == 1) return {base, op.st};
  for (int64_t i = 0; i < n; ++i)
    for (int64_t d = 0; d < D; ++d) scratch[i * D + d] = base[i * op.st + d * op.sd];
  return {scratch, D};
}

// The q, k and v rows of pair (b,h), gathered into the pair's scratch when not unit-stride.
template <class T>
std::array<Rows<T>, 3> pair_rows(const Dims& dm, const Operand<T>& oq, const Operand<T>& ok,
                                 const Operand<T>& ov, int64_t b, int64_t h, T* scratch, const Scratch& sl) {
  return {rows_of(oq, b, h, dm.Tq, dm.Dh, scratch + sl.q), rows_of(ok, b, h, dm.Tk, dm.Dh, scratch + sl.k),
          rows_of(ov, b, h, dm.Tk, dm.Dv, scratch + sl.v)};
}

// Pairs ahead of the one being computed whose rows are asked for (see prefetch_rows).
constexpr int64_t kPrefetchPairs = 2;

// Asks for the cache lines of n rows of D values, row i at p + i·rs (for writing when `write`). A pair's rows
// are scattered — one token's slice every 3 KB in the fused projection — which the hardware prefetchers do
// not follow; inside a training step they come from L3 or DRAM, and the attention of the encoder step took
// twice its time on cache-resident operands.
template <class T>
inline void prefetch_rows(const T* p, int64_t n, int64_t rs, int64_t D, bool write = false) {
  constexpr int64_t kLine = 64 / int64_t(sizeof(T));
  for (int64_t i = 0; i < n; ++i)
    for (int64_t d = 0; d < D; d += kLine) {
      if (write)
        __builtin_prefetch(p + i * rs + d, 1, 3);
      else
        __builtin_prefetch(p + i * rs + d, 0, 3);
    }
}

// The q, k and v rows of pair `pair` of operands read in place (others are gathered, and their gather
// reads them anyway).
template <class T>
inline void prefetch_pair_rows(const Dims& dm, const Operand<T>& oq, const Operand<T>& ok,
                               const Operand<T>& ov, int64_t pair) {
  const int64_t b = pair / dm.H, h = pair % dm.H;
  if (oq.sd == 1) prefetch_rows(oq.p + b * oq.sb + h * oq.sh, dm.Tq, oq.st, dm.Dh);
  if (ok.sd == 1) prefetch_rows(ok.p + b * ok.sb + h * ok.sh, dm.Tk, ok.st, dm.Dh);
  if (ov.sd == 1) prefetch_rows(ov.p + b * ov.sb + h * ov.sh, dm.Tk, ov.st, dm.Dv);
}

#ifdef __AVX512F__
// 16 rows of 16 floats (row j at src[j], rows j >= n read as zeros) -> dst + k·ld, k = 0..15, the
// transposed rows: the classic four-stage in-register shuffle network.
inline void transpose16(const float* const* src, int64_t n, float* dst, int64_t ld) {
  __m512 r[16], t[16];
  for (int j = 0; j < 16; ++j) r[j] = j < n ? _mm512_loadu_ps(src[j]) : _mm512_setzero_ps();
  for (int i = 0; i < 8; ++i) {
    t[2 * i] = _mm512_unpacklo_ps(r[2 * i], r[2 * i + 1]);
    t[2 * i + 1] = _mm512_unpackhi_ps(r[2 * i], r[2 * i + 1]);
  }
  for (int i = 0; i < 4; ++i) {
    r[4 * i + 0] = _mm512_shuffle_ps(t[4 * i + 0], t[4 * i + 2], _MM_SHUFFLE(1, 0, 1, 0));
    r[4 * i + 1] = _mm512_shuffle_ps(t[4 * i + 0], t[4 * i + 2], _MM_SHUFFLE(3, 2, 3, 2));
    r[4 * i + 2] = _mm512_shuffle_ps(t[4 * i + 1], t[4 * i + 3], _MM_SHUFFLE(1, 0, 1, 0));
    r[4 * i + 3] = _mm512_shuffle_ps(t[4 * i + 1], t[4 * i + 3], _MM_SHUFFLE(3, 2, 3, 2));
  }
  for (int i = 0; i < 2; ++i)
    for (int k = 0; k < 4; ++k) {
      t[8 * i + k] = _mm512_shuffle_f32x4(r[8 * i + k], r[8 * i + 4 + k], 0x88);
      t[8 * i + 4 + k] = _mm512_shuffle_f32x4(r[8 * i + k], r[8 * i + 4 + k], 0xdd);
    }
  for (int k = 0; k < 8; ++k) {
    _mm512_storeu_ps(dst + k * ld, _mm512_shuffle_f32x4(t[k], t[8 + k], 0x88));
    _mm512_storeu_ps(dst + (8 + k) * ld, _mm512_shuffle_f32x4(t[k], t[8 + k], 0xdd));
  }
}
#endif

// rows (n,D) -> bt (D,Tkp) transposed, zero in columns [n, Tkp), so that a row-times-matrix product
// vectorizes over keys. kD > 0 fixes D at compile time.
template <class T, int kD>
void transpose_rows(Rows<T> r, int64_t n, int64_t D, int64_t Tkp, T* bt) {
  const int64_t m = kD > 0 ? kD : D;
#ifdef __AVX512F__
  if constexpr (std::is_same_v<T, float>) {
    if (m % 16 == 0) {
      for (int64_t j0 = 0; j0 < Tkp; j0 += 16) {
        const float* src[16];
        const int64_t cnt = std::clamp<int64_t>(n - j0, 0, 16);
        for (int64_t d0 = 0; d0 < m; d0 += 16) {
          for (int64_t j = 0; j < cnt; ++j) src[j] = r[j0 + j] + d0;
          transpose16(src, cnt, bt + d0 * Tkp + j0, Tkp);
        }
      }
      return;
    }
  }
#endif
  if (n < Tkp) std::fill(bt, bt + m * Tkp, T(0));  // one fill, not a tiny memset per row
  for (int64_t j = 0; j < n; ++j) {
    const T* rj = r[j];
    for (int64_t d = 0; d < m; ++d) bt[d * Tkp + j] = rj[d];
  }
}

template <int N>
using Int = std::integral_constant<int, N>;

// out(r) (W,) (+)= Σ_{t ∈ [t0,t1)} coef(r, t) · row(t)[0..W) for the R rows of one block: the R×W sums stay
// in registers and each row(t) is loaded once for all R rows. Small blocks split t into even and odd halves,
// two independent FMA chains. Branch-free: masked keys have exact zero coefficients and add nothing (their
// values must be finite, as in PyTorch). W == 0 means the runtime width w (uncommon head dims), accumulated
// in place one row at a time.
template <class T, int W, int R, bool kAssign, class Coef, class Row, class Out>
inline void block_combine(int64_t w, int64_t t0, int64_t t1, Coef&& coef, Row&& row, Out&& out) {
  if constexpr (W > 0) {
    constexpr int kSplit = R * W * sizeof(T) <= 4 * 64 ? 2 : 1;
    T acc[kSplit][R][W] = {};
    int64_t t = t0;
    for (; t + kSplit <= t1; t += kSplit) {
      for (int h = 0; h < kSplit; ++h) {
        const T* x = row(t + h);
        for (int r = 0; r < R; ++r) {
          const T c = coef(r, t + h);
          WM_SIMD
          for (int d = 0; d < W; ++d) acc[h][r][d] += c * x[d];
        }
      }
    }
    for (; t < t1; ++t) {
      const T* x = row(t);
      for (int r = 0; r < R; ++r) {
        const T c = coef(r, t);
        WM_SIMD
        for (int d = 0; d < W; ++d) acc[0][r][d] += c * x[d];
      }
    }
    for (int r = 0; r < R; ++r) {
      T* y = out(r);
      WM_SIMD
      for (int d = 0; d < W; ++d) {
        const T sum = kSplit == 2 ? acc[0][r][d] + acc[kSplit - 1][r][d] : acc[0][r][d];
        y[d] = kAssign ? sum : y[d] + sum;
      }
    }
  } else {
    for (int r = 0; r < R; ++r) {
      T* y = out(r);
      if constexpr (kAssign) std::fill(y, y + w, T(0));
      for (int64_t t = t0; t < t1; ++t) {
        const T c = coef(r, t);
        const T* x = row(t);
        WM_SIMD
        for (int64_t d = 0; d < w; ++d) y[d] += c * x[d];
      }
    }
  }
}

// Calls f(Int<R>{}) for the runtime R in [1, sizeof...(Rs)].
template <int... Rs, class F>
inline void with_rows(int64_t R, std::integer_sequence<int, Rs...>, F&& f) {
  (void)((R == Rs + 1 ? (f(Int<Rs + 1>{}), true) : false) || ...);
}

// Small product over rows [0, n): out(r) (+)= Σ_t coef(r, t) · row(t), in blocks of as many rows as 16 vector
// registers of sums hold; the last block takes exactly the rows left. span(r0, R) -> {t0, t1}, the t range
// a block needs.
template <class T, int W, bool kAssign, class Span, class Coef, class Row, class Out>
void combine_rows(int64_t n, int64_t w, Span&& span, Coef&& coef, Row&& row, Out&& out) {
  constexpr int kPerRow = std::max<int>(1, int(W * sizeof(T) / 64));  // vector registers per row
  constexpr int kRB = W > 0 ? std::clamp(16 / kPerRow, 1, 16) : 1;
  for (int64_t r0 = 0; r0 < n;) {
    const int64_t R = std::min<int64_t>(kRB, n - r0);
    with_rows(R, std::make_integer_sequence<int, kRB>{}, [&](auto rb) {
      constexpr int kR = decltype(rb)::value;
      const std::pair<int64_t, int64_t> range = span(r0, kR);
      block_combine<T, W, kR, kAssign>(
          w, range.first, range.second, [&](int r, int64_t t) { return coef(r0 + r, t); }, row,
          [&](int r) { return out(r0 + r); });
    });
    r0 += R;
  }
}

// s (n, Tkp) with row stride Tkp = a (n rows of D) · bt (D, Tkp), kW keys at a time.
template <class T>
void rows_times_transposed(int64_t n, int64_t D, int64_t Tkp, const T* a, int64_t a_rs, const T* bt, T* s) {
  for (int64_t j0 = 0; j0 < Tkp; j0 += kW)
    combine_rows<T, kW, true>(
        n, kW, [&](int64_t, int) { return std::pair<int64_t, int64_t>(0, D); },
        [&](int64_t i, int64_t d) { return a[i * a_rs + d]; }, [&](int64_t d) { return bt + d * Tkp + j0; },
        [&](int64_t i) { return s + i * Tkp + j0; });
}

// Runs f(pair, scratch) for every (b,h) pair, pair = b·H + h. Pairs are split into one contiguous range
// per thread, each with its own slice of a pooled scratch buffer; every pair is computed by exactly one
// thread in a fixed order, so results do not depend on the thread count.
template <class T, class F>
void for_pairs(const Dims& d, int64_t per, int64_t work, F&& f) {
  const int64_t pairs = d.pairs();
  if (pairs == 0) return;
  const int64_t chunks = std::min<int64_t>(std::max(1, max_threads()), pairs);
  Tensor scratch = Tensor::empty({chunks * per}, dtype_of<T>());
  T* sp = scratch.data<T>();
  parallel_for(chunks, work, [&](int64_t c0, int64_t c1) {
    for (int64_t c = c0; c < c1; ++c)
      for (int64_t p = pairs * c / chunks; p < pairs * (c + 1) / chunks; ++p) f(p, sp + c * per);
  });
}

// Calls f(std::integral_constant<int, kD>) with kD = the common head dim when it is a common size (the
// loops then have compile-time trip counts), else 0.
template <class F>
void with_head_dim(const Dims& d, F&& f) {
  if (d.Dh == d.Dv && d.Dh == 32)
    f(std::integral_constant<int, 32>{});
  else if (d.Dh == d.Dv && d.Dh == 64)
    f(std::integral_constant<int, 64>{});
  else if (d.Dh == d.Dv && d.Dh == 16)
    f(std::integral_constant<int, 16>{});
  else
    f(std::integral_constant<int, 0>{});
}

// key_padding_mask (B,Tk) of any dtype and layout -> B·Tk flags, 1 = padded key.
std::vector<uint8_t> padding_flags(const Tensor& mask) {
  const int64_t B = mask.size(0), Tk = mask.size(1), s0 = mask.strides()[0], s1 = mask.strides()[1];
  std::vector<uint8_t> flags(B * Tk);
  WM_DISPATCH(mask.dtype(), T, {
    const T* m = mask.data<T>();
    for (int64_t b = 0; b < B; ++b)
      for (int64_t j = 0; j < Tk; ++j) flags[b * Tk + j] = m[b * s0 + j * s1] != T(0);
  });
  return flags;
}

// ------------------------------------------------------------------------------------------- forward

// One pair: q (Tq,Dh), k (Tk,Dh), v (Tk,Dv), padded (Tk,) flags or null -> P (Tq,Tkp), out rows (Tq,Dv) with
// row stride out_rs. Masked keys get exact zeros in P, so the backward needs no mask.
//   P = softmax(scale · q kᵀ + mask),  out = P v
template <class T, int kD>
void forward_pair(const Dims& dm, Rows<T> q, Rows<T> k, Rows<T> v, const uint8_t* padded, T* P, T* out,
                  int64_t out_rs, T* scratch, const Scratch& sl) {
  const T scale = T(dm.scale), ninf = -std::numeric_limits<T>::infinity();
  const int64_t Tq = dm.Tq, Tk = dm.Tk, Tkp = dm.Tkp(), Dh = dm.Dh, Dv = dm.Dv;
  T *kt = scratch + sl.bt, *keep = scratch + sl.keep;
  transpose_rows<T, kD>(k, Tk, Dh, Tkp, kt);
  for (int64_t j = 0; j < Tkp; ++j) keep[j] = j < Tk && !(padded && padded[j]) ? T(1) : T(0);
  rows_times_transposed<T>(Tq, kD > 0 ? kD : Dh, Tkp, q.p, q.rs, kt, P);
  for (int64_t i = 0; i < Tq; ++i) {
    T* pr = P + i * Tkp;
    const int64_t lim = dm.limit(i);
    T lanes[kW];
    for (int64_t l = 0; l < kW; ++l) lanes[l] = ninf;
    for (int64_t j0 = 0; j0 < Tkp; j0 += kW) {
      WM_SIMD
      for (int64_t l = 0; l < kW; ++l) {
        const int64_t j = j0 + l;
        const T x = j < lim && keep[j] != T(0) ? pr[j] * scale : ninf;
        pr[j] = x;
        lanes[l] = x > lanes[l] ? x : lanes[l];
      }
    }
    const T m = lane_max(lanes);
    if (m == ninf) {  // every key masked: zero probabilities, hence a zero output row
      std::fill(pr, pr + Tkp, T(0));
      continue;
    }
    for (int64_t l = 0; l < kW; ++l) lanes[l] = 0;
    for (int64_t j0 = 0; j0 < Tkp; j0 += kW) {
      WM_SIMD
      for (int64_t l = 0; l < kW; ++l) {
        const int64_t j = j0 + l;
        const T e = pr[j] == ninf ? T(0) : simd::exp(pr[j] - m);
        pr[j] = e;
        lanes[l] += e;
      }
    }
    const T inv = T(1) / lane_sum(lanes);
    WM_SIMD
    for (int64_t j = 0; j < Tkp; ++j) pr[j] *= inv;
  }
  combine_rows<T, kD, true>(
      Tq, Dv, [&](int64_t r0, int R) { return std::pair<int64_t, int64_t>(0, dm.limit(r0 + R - 1)); },
      [&](int64_t i, int64_t j) { return P[i * Tkp + j]; }, [&](int64_t j) { return v[j]; },
      [&](int64_t i) { return out + i * out_rs; });
}

// ------------------------------------------------------------------------------------------- backward

// Row strides (in elements) of the output gradient g and of the dq, dk, dv rows a pair writes.
struct GradStrides {
  int64_t g, dq, dk, dv;
};

// One pair, with g = dL/dout (Tq,Dv) contiguous and P (Tq,Tkp) from the forward:
//   dv += Pᵀ g
//   dS = scale · P ∘ (g vᵀ - rowsum(P ∘ g vᵀ))
//   dq += dS k,   dk += dSᵀ q
// dq (Tq,Dh), dk (Tk,Dh), dv (Tk,Dv) are contiguous gradient rows, or null when not needed. Causal limits
// are monotone (limit(i) grows with i, first_query(j) with j), so a block of rows uses its last/first row's.
template <class T, int kD>
void backward_pair(const Dims& dm, Rows<T> q, Rows<T> k, Rows<T> v, const T* P, const T* g, T* dq, T* dk,
                   T* dv, T* scratch, const Scratch& sl, const GradStrides& rs) {
  const T scale = T(dm.scale);
  const int64_t Tq = dm.Tq, Tk = dm.Tk, Tkp = dm.Tkp(), Dh = dm.Dh, Dv = dm.Dv;
  auto queries_of = [&](int64_t j0, int) { return std::pair<int64_t, int64_t>(dm.first_query(j0), Tq); };
  auto keys_of = [&](int64_t r0, int R) { return std::pair<int64_t, int64_t>(0, dm.limit(r0 + R - 1)); };
  if (dv)
    combine_rows<T, kD, false>(
        Tk, Dv, queries_of, [&](int64_t j, int64_t i) { return P[i * Tkp + j]; },
        [&](int64_t i) { return g + i * rs.g; }, [&](int64_t j) { return dv + j * rs.dv; });
  if (!dq && !dk) return;
  T *vt = scratch + sl.bt, *dS = scratch + sl.s;
  transpose_rows<T, kD>(v, Tk, Dv, Tkp, vt);
  rows_times_transposed<T>(Tq, kD > 0 ? kD : Dv, Tkp, g, rs.g, vt, dS);  // dP = g vᵀ
  for (int64_t i = 0; i < Tq; ++i) {
    const T* pr = P + i * Tkp;
    T* ds = dS + i * Tkp;
    T lanes[kW] = {};
    for (int64_t j0 = 0; j0 < Tkp; j0 += kW) {
      WM_SIMD
      for (int64_t l = 0; l < kW; ++l) lanes[l] += pr[j0 + l] * ds[j0 + l];
    }
    const T rsum = lane_sum(lanes);
    WM_SIMD
    for (int64_t j = 0; j < Tkp; ++j) ds[j] = pr[j] == T(0) ? T(0) : scale * pr[j] * (ds[j] - rsum);
  }
  if (dq)
    combine_rows<T, kD, false>(
        Tq, Dh, keys_of, [&](int64_t i, int64_t j) { return dS[i * Tkp + j]; },
        [&](int64_t j) { return k[j]; }, [&](int64_t i) { return dq + i * rs.dq; });
  if (dk)
    combine_rows<T, kD, false>(
        Tk, Dh, queries_of, [&](int64_t j, int64_t i) { return dS[i * Tkp + j]; },
        [&](int64_t i) { return q[i]; }, [&](int64_t j) { return dk + j * rs.dk; });
}

struct AttentionNode : Node {
  Dims dims;
  Tensor P;  // (B,H,Tq,Tkp) attention probabilities, exact zeros where masked and in the padding
  explicit AttentionNode(const Dims& d) : dims(d) {}
  const char* name() const override { return "scaled_dot_product_attention"; }

  void backward(const Tensor& g_in) override {
    const Tensor &q = inputs[0], &k = inputs[1], &v = inputs[2];
    const bool need_q = q.requires_grad(), need_k = k.requires_grad(), need_v = v.requires_grad();
    if (!need_q && !need_k && !need_v) return;
    Tensor g;
    {
      NoGradGuard ng;
      g = g_in.contiguous();  // (B,H,Tq,Dv)
    }
    const Dims& dm = dims;
    const Scratch sl(dm);
    WM_DISPATCH(g.dtype(), T, {
      const Operand<T> oq(q), ok(k), ov(v);
      // Gradient rows, contiguous in (B,H,T,D). A fresh buffer is zeroed pair by pair inside the parallel
      // loop, where its lines are touched anyway, before the pair's kernel adds into it; inputs that alias
      // one tensor share one buffer, which only the first grad_target call finds fresh.
      bool fresh_v = false, fresh_q = false, fresh_k = false;
      T* dvp = need_v ? grad_target(v, fresh_v).data<T>() : nullptr;
      T* dqp = need_q ? grad_target(q, fresh_q).data<T>() : nullptr;
      T* dkp = need_k ? grad_target(k, fresh_k).data<T>() : nullptr;
      const T *gp = g.data<T>(), *pp = P.data<T>();
      const int64_t work = dm.pairs() * dm.Tq * dm.Tk * (2 * dm.Dh + 2 * dm.Dv) * 2;
      with_head_dim(dm, [&](auto kd) {
        constexpr int kD = decltype(kd)::value;
        for_pairs<T>(dm, sl.total, work, [&](int64_t pair, T* scratch) {
          const int64_t b = pair / dm.H, h = pair % dm.H;
          if (pair + kPrefetchPairs < dm.pairs()) prefetch_pair_rows(dm, oq, ok, ov, pair + kPrefetchPairs);
          const auto [qr, kr, vr] = pair_rows(dm, oq, ok, ov, b, h, scratch, sl);
          T* dq = dqp ? dqp + pair * dm.Tq * dm.Dh : nullptr;
          T* dk = dkp ? dkp + pair * dm.Tk * dm.Dh : nullptr;
          T* dv = dvp ? dvp + pair * dm.Tk * dm.Dv : nullptr;
          if (fresh_v) std::fill(dv, dv + dm.Tk * dm.Dv, T(0));
          if (fresh_q) std::fill(dq, dq + dm.Tq * dm.Dh, T(0));
          if (fresh_k) std::fill(dk, dk + dm.Tk * dm.Dh, T(0));
          backward_pair<T, kD>(dm, qr, kr, vr, pp + pair * dm.Tq * dm.Tkp(), gp + pair * dm.Tq * dm.Dv, dq,
                               dk, dv, scratch, sl, {dm.Dv, dm.Dh, dm.Dh, dm.Dv});
        });
      });
    });
  }
};

// Runs the forward over every (b,h) pair. Returns the (B,H,Tq,Dv) output whose storage is (B,Tq,H,Dv)
// contiguous; when `P` is non-null it receives the probabilities the backward needs.
Tensor attention_forward(const Tensor& q, const Tensor& k, const Tensor& v, const Dims& dm,
                         const std::vector<uint8_t>& flags, Tensor* P_out) {
  const bool save = P_out != nullptr;

  // Output storage (B,Tq,H,Dv) contiguous, exposed as (B,H,Tq,Dv).
  Tensor storage = Tensor::empty({dm.B, dm.Tq, dm.H, dm.Dv}, q.dtype());
  Tensor out = make_view(storage, {dm.B, dm.H, dm.Tq, dm.Dv}, {dm.Tq * dm.H * dm.Dv, dm.Dv, dm.H * dm.Dv, 1},
                         storage.offset());
  Tensor P = save ? Tensor::empty({dm.B, dm.H, dm.Tq, dm.Tkp()}, q.dtype()) : Tensor();
  const Scratch sl(dm);
  WM_DISPATCH(q.dtype(), T, {
    const Operand<T> oq(q), ok(k), ov(v);
    T* op_out = storage.data<T>();
    T* pp = save ? P.data<T>() : nullptr;
    const uint8_t* fp = flags.empty() ? nullptr : flags.data();
    const int64_t work = dm.pairs() * dm.Tq * dm.Tk * (dm.Dh + dm.Dv) * 2;
    with_head_dim(dm, [&](auto kd) {
      constexpr int kD = decltype(kd)::value;
      for_pairs<T>(dm, sl.total, work, [&](int64_t pair, T* scratch) {
        const int64_t b = pair / dm.H, h = pair % dm.H;
        if (pair + kPrefetchPairs < dm.pairs()) prefetch_pair_rows(dm, oq, ok, ov, pair + kPrefetchPairs);
        const auto [qr, kr, vr] = pair_rows(dm, oq, ok, ov, b, h, scratch, sl);
        T* prob = pp ? pp + pair * dm.Tq * dm.Tkp() : scratch + sl.p;
        forward_pair<T, kD>(dm, qr, kr, vr, fp ? fp + b * dm.Tk : nullptr, prob,
                            op_out + (b * dm.Tq * dm.H + h) * dm.Dv, dm.H * dm.Dv, scratch, sl);
      });
    });
  });
  if (save) *P_out = P;
  return out;
}

}  // namespace

Tensor scaled_dot_product_attention(const Tensor& q, const Tensor& k, const Tensor& v, bool causal,
                                    const Tensor& key_padding_mask, double scale) {
  const char* op = "scaled_dot_product_attention";
  auto fail = [&](const std::string& why) {
    throw std::invalid_argument(std::string(op) + ": " + why + " (q " + q.shape().str() + ", k " +
                                k.shape().str() + ", v " + v.shape().str() + ")");
  };
  if (q.dim() != 4 || k.dim() != 4 || v.dim() != 4) fail("q, k and v must be 4-d (B,H,T,D)");
  check_same_dtype(q, k, op);
  check_same_dtype(q, v, op);
  if (k.size(0) != q.size(0) || v.size(0) != q.size(0) || k.size(1) != q.size(1) || v.size(1) != q.size(1))
    fail("batch and head dims of q, k and v differ");
  if (k.size(3) != q.size(3))
    fail("q head dim " + std::to_string(q.size(3)) + " != k head dim " + std::to_string(k.size(3)));
  if (v.size(2) != k.size(2))
    fail("k has " + std::to_string(k.size(2)) + " keys, v has " + std::to_string(v.size(2)));
  Dims dm{q.size(0), q.size(1), q.size(2), k.size(2), q.size(3), v.size(3), causal, scale};
  if (dm.scale < 0) dm.scale = 1.0 / std::sqrt(double(std::max<int64_t>(dm.Dh, 1)));
  std::vector<uint8_t> flags;
  if (key_padding_mask.defined()) {
    if (key_padding_mask.dim() != 2 || key_padding_mask.size(0) != dm.B || key_padding_mask.size(1) != dm.Tk)
      throw std::invalid_argument(std::string(op) + ": key_padding_mask " + key_padding_mask.shape().str() +
                                  " must be (B,Tk) = (" + std::to_string(dm.B) + "," + std::to_string(dm.Tk) +
                                  ") for q " + q.shape().str() + ", k " + k.shape().str());
    flags = padding_flags(key_padding_mask);
  }
  Tensor P;
  Tensor out = attention_forward(q, k, v, dm, flags, needs_history({&q, &k, &v}) ? &P : nullptr);
  if (auto* node = record<AttentionNode>(out, {q, k, v}, dm)) node->P = P;
  return out;
}

}  // namespace wm

namespace wm {

namespace {

// Backward of self_attention_qkv: each (b,h) pair writes its dq, dk, dv rows straight into the gradient of
// the fused projection (B,T,3·D), so the head split costs no copies in either direction.
struct SelfAttentionQKVNode : Node {
  Dims dims;
  Tensor P, qkv;  // probabilities and the contiguous projection the forward read
  explicit SelfAttentionQKVNode(const Dims& d) : dims(d) {}
  const char* name() const override { return "self_attention_qkv"; }
  void backward(const Tensor& g) override {
    const Tensor& in = inputs[0];
    if (!in.requires_grad()) return;
    const Dims& dm = dims;
    const Scratch sl(dm);
    const int64_t D = dm.H * dm.Dh, row = 3 * D;
    WM_DISPATCH(g.dtype(), T, {
      const Shape st{dm.Tq * row, dm.Dh, row, 1};
      const Shape shape{dm.B, dm.H, dm.Tq, dm.Dh};
      const Operand<T> oq(make_view(qkv, shape, st, qkv.offset())),
          ok(make_view(qkv, shape, st, qkv.offset() + D)),
          ov(make_view(qkv, shape, st, qkv.offset() + 2 * D));
      bool fresh;
      T* dp = grad_target(in, fresh).data<T>();
      const T *gp = g.data<T>(), *pp = P.data<T>();
      const int64_t work = dm.pairs() * dm.Tq * dm.Tk * 4 * dm.Dh * 2;
      with_head_dim(dm, [&](auto kd) {
        constexpr int kD = decltype(kd)::value;
        for_pairs<T>(dm, sl.total, work, [&](int64_t pair, T* scratch) {
          const int64_t b = pair / dm.H, h = pair % dm.H;
          if (const int64_t ahead = pair + kPrefetchPairs; ahead < dm.pairs()) {
            const int64_t ab = ahead / dm.H, ah = ahead % dm.H;
            prefetch_pair_rows(dm, oq, ok, ov, ahead);
            prefetch_rows(gp + ab * dm.Tq * D + ah * dm.Dh, dm.Tq, D, dm.Dh);
            for (int s = 0; s < 3; ++s)
              prefetch_rows(dp + ab * dm.Tq * row + s * D + ah * dm.Dh, dm.Tq, row, dm.Dh, true);
          }
          const auto [qr, kr, vr] = pair_rows(dm, oq, ok, ov, b, h, scratch, sl);
          T* dq = dp + b * dm.Tq * row + h * dm.Dh;
          if (fresh)  // this pair's slices of a new buffer; pairs cover it exactly once
            for (int64_t t = 0; t < dm.Tq; ++t)
              for (int s = 0; s < 3; ++s) std::fill(dq + t * row + s * D, dq + t * row + s * D + dm.Dh, T(0));
          backward_pair<T, kD>(dm, qr, kr, vr, pp + pair * dm.Tq * dm.Tkp(), gp + b * dm.Tq * D + h * dm.Dh,
                               dq, dq + D, dq + 2 * D, scratch, sl, {D, row, row, row});
        });
      });
    });
  }
};

}  // namespace

Tensor self_attention_qkv(const Tensor& qkv_in, int heads, bool causal, const Tensor& key_padding_mask) {
  const char* op = "self_attention_qkv";
  if (qkv_in.dim() != 3 || heads <= 0 || qkv_in.size(2) % (3 * heads) != 0)
    throw std::invalid_argument(std::string(op) + ": expected (B,T,3·heads·Dh) with heads " +
                                std::to_string(heads) + ", got " + qkv_in.shape().str());
  const int64_t B = qkv_in.size(0), Tn = qkv_in.size(1), C = qkv_in.size(2), D = C / 3, Dh = D / heads;
  Tensor qkv;
  {
    NoGradGuard ng;
    qkv = qkv_in.contiguous();
  }
  const Shape st{Tn * C, Dh, C, 1}, shape{B, heads, Tn, Dh};
  Tensor q = make_view(qkv, shape, st, qkv.offset()), k = make_view(qkv, shape, st, qkv.offset() + D),
         v = make_view(qkv, shape, st, qkv.offset() + 2 * D);
  Dims dm{B, heads, Tn, Tn, Dh, Dh, causal, 1.0 / std::sqrt(double(std::max<int64_t>(Dh, 1)))};
  std::vector<uint8_t> flags;
  if (key_padding_mask.defined()) {
    if (key_padding_mask.dim() != 2 || key_padding_mask.size(0) != B || key_padding_mask.size(1) != Tn)
      throw std::invalid_argument(std::string(op) + ": key_padding_mask " + key_padding_mask.shape().str() +
                                  " must be (B,T) for qkv " + qkv_in.shape().str());
    flags = padding_flags(key_padding_mask);
  }
  Tensor P;
  Tensor out = attention_forward(q, k, v, dm, flags, needs_history({&qkv_in}) ? &P : nullptr);
  // out is (B,H,T,Dh) over (B,T,H,Dh) storage: merging the heads is a view.
  Tensor y = make_view(out, {B, Tn, D}, {Tn * D, D, 1}, out.offset());
  if (auto* node = record<SelfAttentionQKVNode>(y, {qkv_in}, dm)) node->P = P, node->qkv = qkv;
  return y;
}

}  // namespace wm
