// Convolution: forward and backward side by side. Paths (chosen by geometry, see conv.h):
//   general    im2col of one sample into a per-worker scratch, then one GEMM per group;
//   pointwise  the same with the sample itself as the column matrix (no im2col);
//   depthwise  3x3 / padding 1 / stride 1 or 2 with groups == C: direct loops over zero-bordered planes.
// Every path parallelizes over samples (or sample-channel planes). Weight and bias gradients are summed
// per fixed chunk of samples into private partials, and the partials are added in chunk order.
#include "core/ops/conv.h"

#include <algorithm>
#include <atomic>
#include <cassert>
#include <cstdint>
#include <string>

#include "core/autograd.h"
#include "core/gemm.h"
#include "core/parallel.h"
#include "core/simd_math.h"

namespace wm {

namespace {

struct ConvGeom {
  int64_t N, C_in, H, W;  // input
  int64_t C_out, kH, kW;  // weight
  int64_t Ho, Wo;         // output
  int64_t sh, sw, ph, pw, groups;

  int64_t cin_g() const { return C_in / groups; }
  int64_t cout_g() const { return C_out / groups; }
  int64_t K() const { return cin_g() * kH * kW; }  // rows of one group's column matrix
  int64_t HW() const { return H * W; }
  int64_t HWo() const { return Ho * Wo; }
  bool pointwise() const { return kH == 1 && kW == 1 && sh == 1 && sw == 1 && ph == 0 && pw == 0; }
  bool depthwise3x3() const {
    return groups == C_in && C_out == C_in && kH == 3 && kW == 3 && sh == sw && (sh == 1 || sh == 2) &&
           ph == 1 && pw == 1;
  }
};

// ------------------------------------------------------------------------------------------- workers

// Workers for `tasks` independent tasks of `work` scalar operations in all; also the scratch slot count.
int worker_count(int64_t tasks, int64_t work) {
  if (work < kParallelGrain) return 1;
  return int(std::clamp<int64_t>(tasks, 1, max_threads()));
}

// Calls f(worker, t0, t1) on contiguous blocks [t0, t1) of the tasks, handed out dynamically (see
// parallel_for_dynamic): a task's result never depends on the worker that runs it, `worker` only indexes
// per-worker scratch. With one worker the call stays outside any parallel region, so the GEMMs inside
// may thread themselves (one big sample).
template <class F>
void run_workers(int workers, int64_t tasks, F&& f) {
  if (tasks <= 0) return;
  if (workers <= 1) {
    f(0, int64_t(0), tasks);
    return;
  }
  const int64_t block = std::max<int64_t>(1, tasks / (8 * int64_t(workers)));
  std::atomic<int64_t> next{0};
#pragma omp parallel num_threads(workers)
  {
    const int wk = omp_get_thread_num();
    for (int64_t t0 = next.fetch_add(block); t0 < tasks; t0 = next.fetch_add(block))
      f(wk, t0, std::min(tasks, t0 + block));
  }
}

// Weight and bias gradients are summed per chunk of samples, then over chunks in order. The chunking
// depends only on N, so the summation order (and the result) does not depend on the thread count.
constexpr int64_t kMaxChunks = 32;
int64_t chunk_count(int64_t n) { return std::max<int64_t>(1, std::min(n, kMaxChunks)); }

// dst[i] += Σ_chunk partial[chunk·pitch + i] for i < n, chunks added in order.
template <class T>
void add_partials(T* dst, const T* partial, int64_t n, int64_t chunks, int64_t pitch) {
  parallel_for(n, n * chunks, [&](int64_t i0, int64_t i1) {
    for (int64_t i = i0; i < i1; ++i) {
      T s = 0;
      for (int64_t c = 0; c < chunks; ++c) s += partial[c * pitch + i];
      dst[i] += s;
    }
  });
}

// --------------------------------------------------------------------------------------- im2col path

// Output indices o in [lo, hi) whose input index o·s − p + k falls inside [0, n_in).
void valid_range(int64_t n_in, int64_t n_out, int64_t s, int64_t p, int64_t k, int64_t& lo, int64_t& hi) {
  const int64_t off = k - p;
  lo = off >= 0 ? 0 : (-off + s - 1) / s;
  const int64_t top = n_in - 1 - off;
  hi = top < 0 ? 0 : std::min(n_out, top / s + 1);
  lo = std::min(lo, hi);
}

// x (C_in,H,W) of one sample -> col (C_in·kH·kW, Ho·Wo): row (c,kh,kw) holds the input pixel under tap
// (kh,kw) of every output position, zero where the window hangs over the padding.
template <class T>
void im2col(const T* x, T* col, const ConvGeom& g) {
  const int64_t Wo = g.Wo, HWo = g.HWo();
  for (int64_t c = 0; c < g.C_in; ++c) {
    for (int64_t kh = 0; kh < g.kH; ++kh) {
      int64_t oh0, oh1;
      valid_range(g.H, g.Ho, g.sh, g.ph, kh, oh0, oh1);
      for (int64_t kw = 0; kw < g.kW; ++kw) {
        int64_t ow0, ow1;
        valid_range(g.W, g.Wo, g.sw, g.pw, kw, ow0, ow1);
        T* row = col + ((c * g.kH + kh) * g.kW + kw) * HWo;
        std::fill(row, row + oh0 * Wo, T(0));
        for (int64_t oh = oh0; oh < oh1; ++oh) {
          T* dst = row + oh * Wo;
          const int64_t base = (c * g.H + oh * g.sh - g.ph + kh) * g.W + kw - g.pw;  // + ow·sw
          std::fill(dst, dst + ow0, T(0));
          for (int64_t ow = ow0; ow < ow1; ++ow) dst[ow] = x[base + ow * g.sw];
          std::fill(dst + ow1, dst + Wo, T(0));
        }
        std::fill(row + oh1 * Wo, row + HWo, T(0));
      }
    }
  }
}

// The adjoint of im2col: dx (C_in,H,W) += col (C_in·kH·kW, Ho·Wo) scattered back to the input pixels.
template <class T>
void col2im_add(const T* col, T* dx, const ConvGeom& g) {
  const int64_t Wo = g.Wo, HWo = g.HWo();
  for (int64_t c = 0; c < g.C_in; ++c) {
    for (int64_t kh = 0; kh < g.kH; ++kh) {
      int64_t oh0, oh1;
      valid_range(g.H, g.Ho, g.sh, g.ph, kh, oh0, oh1);
      for (int64_t kw = 0; kw < g.kW; ++kw) {
        int64_t ow0, ow1;
        valid_range(g.W, g.Wo, g.sw, g.pw, kw, ow0, ow1);
        const T* row = col + ((c * g.kH + kh) * g.kW + kw) * HWo;
        for (int64_t oh = oh0; oh < oh1; ++oh) {
          const T* src = row + oh * Wo;
          const int64_t base = (c * g.H + oh * g.sh - g.ph + kh) * g.W + kw - g.pw;
          for (int64_t ow = ow0; ow < ow1; ++ow) dx[base + ow * g.sw] += src[ow];
        }
      }
    }
  }
}

// x (N,C_in,H,W), w (C_out, C_in/groups·kH·kW), b (C_out) or null -> y (N,C_out,Ho,Wo).
// Per sample and group: y_g (C_out/groups, Ho·Wo) = w_g · col_g (K, Ho·Wo).
template <class T>
void conv_forward(const T* x, const T* w, const T* b, T* y, const ConvGeom& g) {
  const int64_t K = g.K(), HWo = g.HWo(), cog = g.cout_g();
  const bool direct = g.pointwise();
  const int64_t col_elems = direct ? 0 : g.groups * K * HWo;
  const int workers = worker_count(g.N, 2 * g.N * g.C_out * K * HWo);
  Tensor scratch = Tensor::empty({std::max<int64_t>(1, workers * col_elems)}, dtype_of<T>());
  T* sp = scratch.data<T>();
  run_workers(workers, g.N, [&](int wk, int64_t n0, int64_t n1) {
    T* col = sp + wk * col_elems;
    for (int64_t n = n0; n < n1; ++n) {
      const T* xn = x + n * g.C_in * g.HW();
      if (!direct) im2col(xn, col, g);
      const T* cn = direct ? xn : col;
      T* yn = y + n * g.C_out * HWo;
      for (int64_t gr = 0; gr < g.groups; ++gr)
        gemm::gemm<T>(cog, HWo, K, 1, w + gr * cog * K, K, 1, cn + gr * K * HWo, HWo, 1, 0,
                      yn + gr * cog * HWo, HWo, 1);
      if (b) {
        // The sample's output is still in cache right after its GEMM.
        for (int64_t co = 0; co < g.C_out; ++co) {
          T* row = yn + co * HWo;
          const T bv = b[co];
          WM_SIMD
          for (int64_t i = 0; i < HWo; ++i) row[i] += bv;
        }
      }
    }
  });
}

// gy (N,C_out,Ho,Wo) -> dx (N,C_in,H,W) += (= when `fresh`: dx holds no gradient yet, and skipping its
// zero fill saves a pass over an activation-sized buffer), dw (C_out,K) +=, db (C_out) +=; each output
// may be null (not needed), and x / w may be null when dw / dx is not needed.
//   dw_gᵀ += col_g (K, Ho·Wo) · gy_gᵀ,   dcol_g = w_gᵀ · gy_g,   dx += col2im(dcol)
// The weight gradient is accumulated transposed, (K, C_out/groups) per group: the GEMM's register tile
// is 14 rows by 32 columns, and for the adapter's pw 33->64 layer (K = 33) the untransposed product
// would have 33 columns, i.e. a second, almost empty column panel (measured 1.35x slower).
template <class T>
void conv_backward(const T* x, const T* w, const T* gy, T* dx, bool fresh, T* dw, T* db, const ConvGeom& g) {
  const int64_t K = g.K(), HWo = g.HWo(), cog = g.cout_g(), CK = g.groups * K;
  const bool direct = g.pointwise();
  const int64_t chunks = chunk_count(g.N);
  const int64_t w_elems = g.C_out * K, pitch = w_elems + g.C_out;  // a partial: dw, then db
  Tensor partial;
  if (dw || db) partial = Tensor::empty({chunks * pitch}, dtype_of<T>());
  T* pp = partial.defined() ? partial.data<T>() : nullptr;
  const int64_t col_elems = !direct && dw ? CK * HWo : 0, dcol_elems = !direct && dx ? CK * HWo : 0;
  const int64_t gemms = (dx ? 1 : 0) + (dw ? 1 : 0);
  const int workers = worker_count(chunks, 2 * g.N * g.C_out * K * HWo * gemms + g.N * g.C_out * HWo);
  Tensor scratch = Tensor::empty({std::max<int64_t>(1, workers * (col_elems + dcol_elems))}, dtype_of<T>());
  T* sp = scratch.data<T>();
  run_workers(workers, chunks, [&](int wk, int64_t c0, int64_t c1) {
    T* col = sp + wk * (col_elems + dcol_elems);
    T* dcol = col + col_elems;
    for (int64_t ch = c0; ch < c1; ++ch) {
      T* pdw = pp ? pp + ch * pitch : nullptr;
      T* pdb = pp ? pdw + w_elems : nullptr;
      if (pp) std::fill(pdw, pdw + pitch, T(0));
      for (int64_t n = g.N * ch / chunks; n < g.N * (ch + 1) / chunks; ++n) {
        const T* gyn = gy + n * g.C_out * HWo;
        if (dw) {
          const T* xn = x + n * g.C_in * g.HW();
          if (!direct) im2col(xn, col, g);
          const T* cn = direct ? xn : col;
          for (int64_t gr = 0; gr < g.groups; ++gr)
            gemm::gemm<T>(K, cog, HWo, 1, cn + gr * K * HWo, HWo, 1, gyn + gr * cog * HWo, 1, HWo, 1,
                          pdw + gr * K * cog, cog, 1);
        }
        if (db) {
          for (int64_t co = 0; co < g.C_out; ++co) {
            const T* row = gyn + co * HWo;
            T s = 0;
#pragma omp simd reduction(+ : s)
            for (int64_t i = 0; i < HWo; ++i) s += row[i];
            pdb[co] += s;
          }
        }
        if (dx) {
          T* dxn = dx + n * g.C_in * g.HW();
          // Pointwise: the column matrix is dx itself, so the GEMM accumulates straight into it.
          T* dst = direct ? dxn : dcol;
          for (int64_t gr = 0; gr < g.groups; ++gr)
            gemm::gemm<T>(K, HWo, cog, 1, w + gr * cog * K, 1, K, gyn + gr * cog * HWo, HWo, 1,
                          direct && !fresh ? 1 : 0, dst + gr * K * HWo, HWo, 1);
          if (!direct) {
            if (fresh) std::fill(dxn, dxn + g.C_in * g.HW(), T(0));  // the sample's share, still in cache
            col2im_add(dcol, dxn, g);
          }
        }
      }
    }
  });
  if (dw) {
    // dw[(gr·cog + co)·K + k] += Σ_chunk partial[gr][k][co]
    parallel_for(w_elems, w_elems * chunks, [&](int64_t i0, int64_t i1) {
      for (int64_t i = i0; i < i1; ++i) {
        const int64_t k = i % K, gco = i / K, gr = gco / cog, co = gco % cog;
        const T* src = pp + (gr * K + k) * cog + co;
        T s = 0;
        for (int64_t c = 0; c < chunks; ++c) s += src[c * pitch];
        dw[i] += s;
      }
    });
  }
  if (db) add_partials(db, pp + w_elems, g.C_out, chunks, pitch);
}

// ---------------------------------------------------------------------------------------- depthwise

// Depthwise 3x3, padding 1, stride S ∈ {1, 2}. Each (sample, channel) plane is first copied into zero-
// bordered scratch so that every tap of the 3x3 window becomes one branch-free stream over the whole
// plane, handled as a flat array: output i = oh·Q + ow with pitch Q = Wo + 2 (the two extra columns of a
// row see zeros or produce throw-away values). Flat loops matter for the adapter's small planes (8x8
// outputs), where per-row loops would spend more on loop overhead and horizontal sums than on arithmetic.
//   S = 1: xq[a·Q + b] = x[a−1][b−1]; tap (kh,kw) of output i reads xq[i + kh·Q + kw].
//   S = 2: two row-phase planes with pitch 2Q, xq[pr][a·2Q + b] = x[2a+pr−1][b−1]; tap (kh,kw) of
//          output i reads xq[kh%2][2i + (kh/2)·2Q + kw] (stride-2 loads, which vectorize as load pairs
//          plus a permute).
// The output gradient is copied likewise, gq[(oh+1)·Q + ow + 1] = gy[oh][ow] with a zero border.
struct DwGeom {
  int64_t H, W, Ho, Wo, s;
  int64_t Q;       // pitch of the flat output index
  int64_t plane;   // elements per x scratch plane (one for S = 1, two for S = 2); the flat loops read
                   // up to two elements past the last full row
  int64_t gplane;  // elements of gq
  int64_t xpitch() const { return s == 1 ? Q : 2 * Q; }
  int64_t xq_elems() const { return s * plane; }
  // Where tap k = 3·kh + kw of output 0 sits in xq.
  int64_t tap(int k) const {
    const int kh = k / 3, kw = k % 3;
    return s == 1 ? kh * Q + kw : (kh % 2) * plane + (kh / 2) * 2 * Q + kw;
  }
};

DwGeom dw_geom(const ConvGeom& g) {
  const int64_t Q = g.Wo + 2;
  const int64_t plane = g.sh == 1 ? (g.Ho + 2) * Q + 2 : (g.Ho + 2) * 2 * Q + 2;
  return DwGeom{g.H, g.W, g.Ho, g.Wo, g.sh, Q, plane, (g.Ho + 2) * Q + 2};
}

// x plane (H,W) -> xq; entries outside the image keep the zeros written when the scratch was set up.
template <class T>
void dw_pack_x(const T* x, T* xq, const DwGeom& p) {
  for (int64_t h = 0; h < p.H; ++h) {
    const int64_t r = h + 1;  // padded row
    T* row = p.s == 1 ? xq + r * p.Q + 1 : xq + (r % 2) * p.plane + (r / 2) * 2 * p.Q + 1;
    const T* src = x + h * p.W;
    WM_SIMD
    for (int64_t w = 0; w < p.W; ++w) row[w] = src[w];
  }
}

// gy plane (Ho,Wo) -> interior of gq.
template <class T>
void dw_pack_gy(const T* gy, T* gq, const DwGeom& p) {
  for (int64_t oh = 0; oh < p.Ho; ++oh) {
    T* row = gq + (oh + 1) * p.Q + 1;
    const T* src = gy + oh * p.Wo;
    WM_SIMD
    for (int64_t ow = 0; ow < p.Wo; ++ow) row[ow] = src[ow];
  }
}

// xq, k (3,3), bias -> y plane (Ho,Wo), computed flat into tmp (Ho·Q) and then copied out row by row
// (streamed past the caches when `stream`).
template <int S, class T>
void dw_forward_plane(const T* xq, const T* k, T bias, T* tmp, T* y, bool stream, const DwGeom& p) {
  const T k0 = k[0], k1 = k[1], k2 = k[2], k3 = k[3], k4 = k[4], k5 = k[5], k6 = k[6], k7 = k[7], k8 = k[8];
  const T *x0 = xq + p.tap(0), *x1 = xq + p.tap(1), *x2 = xq + p.tap(2), *x3 = xq + p.tap(3);
  const T *x4 = xq + p.tap(4), *x5 = xq + p.tap(5), *x6 = xq + p.tap(6), *x7 = xq + p.tap(7);
  const T* x8 = xq + p.tap(8);
  const int64_t n = p.Ho * p.Q;
  WM_SIMD
  for (int64_t i = 0; i < n; ++i)
    tmp[i] = bias + k0 * x0[S * i] + k1 * x1[S * i] + k2 * x2[S * i] + k3 * x3[S * i] + k4 * x4[S * i] +
             k5 * x5[S * i] + k6 * x6[S * i] + k7 * x7[S * i] + k8 * x8[S * i];
  for (int64_t oh = 0; oh < p.Ho; ++oh) {
    const T* src = tmp + oh * p.Q;
    T* out = y + oh * p.Wo;
    if (stream) {
      simd::stream_copy(src, out, p.Wo);
      continue;
    }
    WM_SIMD
    for (int64_t ow = 0; ow < p.Wo; ++ow) out[ow] = src[ow];
  }
}

// gq, xq (or null: bias only) -> part (10) +=: Σ gy·x under each of the 9 taps, then Σ gy. The flat range
// covers the two pad columns of each row too, where gq is zero.
template <int S, class T>
void dw_param_grad_plane(const T* xq, const T* gq, T* part, const DwGeom& p) {
  const int64_t n = p.Ho * p.Q;
  const T* g = gq + p.Q + 1;
  if (!xq) {
    T s = 0;
#pragma omp simd reduction(+ : s)
    for (int64_t i = 0; i < n; ++i) s += g[i];
    part[9] += s;
    return;
  }
  const T *x0 = xq + p.tap(0), *x1 = xq + p.tap(1), *x2 = xq + p.tap(2), *x3 = xq + p.tap(3);
  const T *x4 = xq + p.tap(4), *x5 = xq + p.tap(5), *x6 = xq + p.tap(6), *x7 = xq + p.tap(7);
  const T* x8 = xq + p.tap(8);
  T a0 = 0, a1 = 0, a2 = 0, a3 = 0, a4 = 0, a5 = 0, a6 = 0, a7 = 0, a8 = 0, a9 = 0;
#pragma omp simd reduction(+ : a0, a1, a2, a3, a4, a5, a6, a7, a8, a9)
  for (int64_t i = 0; i < n; ++i) {
    const T v = g[i];
    a0 += v * x0[S * i], a1 += v * x1[S * i], a2 += v * x2[S * i], a3 += v * x3[S * i];
    a4 += v * x4[S * i], a5 += v * x5[S * i], a6 += v * x6[S * i], a7 += v * x7[S * i];
    a8 += v * x8[S * i], a9 += v;
  }
  part[0] += a0, part[1] += a1, part[2] += a2, part[3] += a3, part[4] += a4;
  part[5] += a5, part[6] += a6, part[7] += a7, part[8] += a8, part[9] += a9;
}

// gq, k (3,3) -> dx plane (H,W) += (= when `fresh`, streamed past the caches when also `stream`, stride 2
// only). tmp: scratch of 2·plane elements (stride 2 only).
template <int S, class T>
void dw_input_grad_plane(const T* gq, const T* k, T* tmp, T* dx, bool fresh, bool stream, const DwGeom& p) {
  const int64_t W = p.W, Q = p.Q;
  const T k0 = k[0], k1 = k[1], k2 = k[2], k3 = k[3], k4 = k[4], k5 = k[5], k6 = k[6], k7 = k[7], k8 = k[8];
  if constexpr (S == 1) {
    // dx[ih][iw] = Σ k[kh][kw]·gy[ih+1−kh][iw+1−kw] = Σ k[kh][kw]·gq[(ih+2−kh)·Q + iw+2−kw]
    for (int64_t ih = 0; ih < p.H; ++ih) {
      const T *q0 = gq + (ih + 2) * Q, *q1 = q0 - Q, *q2 = q1 - Q;  // kh = 0, 1, 2
      T* out = dx + ih * W;
      auto v = [&](int64_t iw) {
        return k0 * q0[iw + 2] + k1 * q0[iw + 1] + k2 * q0[iw] + k3 * q1[iw + 2] + k4 * q1[iw + 1] +
               k5 * q1[iw] + k6 * q2[iw + 2] + k7 * q2[iw + 1] + k8 * q2[iw];
      };
      if (fresh) {
        WM_SIMD
        for (int64_t iw = 0; iw < W; ++iw) out[iw] = v(iw);
      } else {
        WM_SIMD
        for (int64_t iw = 0; iw < W; ++iw) out[iw] += v(iw);
      }
    }
  } else {
    // By phase: padded input row r = ih + 1 = 2a + pr and column j = iw + 1 = 2b + pc get taps with
    // kh ≡ pr and kw ≡ pc (mod 2) only, and tap 0 reads gy one row (column) further than tap 2. With
    // g_rc = gq[i + r·Q + c] for i = a·Q + b, the four phases are 4-, 2-, 2- and 1-tap stencils, stored
    // interleaved by column into two row-phase planes d[pr][a·2Q + j] (pitch 2Q, like xq).
    T *d0 = tmp, *d1 = tmp + p.plane;
    const int64_t n = (p.H / 2 + 1) * Q;
    WM_SIMD
    for (int64_t i = 0; i < n; ++i) {
      const T g11 = gq[i + Q + 1], g10 = gq[i + Q], g01 = gq[i + 1], g00 = gq[i];
      d0[2 * i] = k0 * g11 + k2 * g10 + k6 * g01 + k8 * g00;
      d0[2 * i + 1] = k1 * g11 + k7 * g01;
      d1[2 * i] = k3 * g11 + k5 * g10;
      d1[2 * i + 1] = k4 * g11;
    }
    for (int64_t ih = 0; ih < p.H; ++ih) {
      const int64_t r = ih + 1;
      const T* src = (r % 2 ? d1 : d0) + (r / 2) * 2 * Q + 1;
      T* out = dx + ih * W;
      if (fresh && stream) {
        simd::stream_copy(src, out, W);
      } else if (fresh) {
        WM_SIMD
        for (int64_t iw = 0; iw < W; ++iw) out[iw] = src[iw];
      } else {
        WM_SIMD
        for (int64_t iw = 0; iw < W; ++iw) out[iw] += src[iw];
      }
    }
  }
}

// x (N,C,H,W), w (C,1,3,3), b (C) or null -> y (N,C,Ho,Wo); one task per (sample, channel) plane.
template <int S, class T>
void dw_forward(const T* x, const T* w, const T* b, T* y, const ConvGeom& g) {
  const DwGeom p = dw_geom(g);
  const int64_t planes = g.N * g.C_in, slot = p.xq_elems() + p.Ho * p.Q;
  const int workers = worker_count(planes, 18 * planes * g.HWo());
  const bool stream = planes * g.HWo() * int64_t(sizeof(T)) >= simd::kStreamBytes;
  Tensor scratch = Tensor::empty({workers * slot}, dtype_of<T>());
  T* sp = scratch.data<T>();
  run_workers(workers, planes, [&](int wk, int64_t t0, int64_t t1) {
    T* xq = sp + wk * slot;
    T* tmp = xq + p.xq_elems();
    std::fill(xq, xq + slot, T(0));
    for (int64_t t = t0; t < t1; ++t) {
      const int64_t c = t % g.C_in;
      if (t + 1 < t1) simd::prefetch(x + (t + 1) * g.HW(), g.HW());  // as in dw_backward
      dw_pack_x(x + t * g.HW(), xq, p);
      dw_forward_plane<S>(xq, w + c * 9, b ? b[c] : T(0), tmp, y + t * g.HWo(), stream, p);
    }
    if (stream) simd::stream_fence();
  });
}

// gy (N,C,Ho,Wo) -> dx (N,C,H,W) += (= when `fresh`), dw (C,1,3,3) +=, db (C) +=, each optional. A task is a
// chunk of samples (times a block of channels when there are fewer chunks than threads) and walks its planes
// in memory order: sample-major, so that consecutive planes are adjacent and the hardware prefetcher keeps
// streaming (a channel-major walk jumps C·H·W elements, a new page, every plane). The dw/db partial of
// each (chunk, channel) sums its planes in sample order whatever the channel blocking.
template <int S, class T>
void dw_backward(const T* x, const T* w, const T* gy, T* dx, bool fresh, T* dw, T* db, const ConvGeom& g) {
  const DwGeom p = dw_geom(g);
  const int64_t C = g.C_in, chunks = chunk_count(g.N);
  const int64_t cblocks = std::clamp<int64_t>((2 * max_threads() + chunks - 1) / chunks, 1, C);
  const int64_t tasks = chunks * cblocks;
  constexpr int64_t kPitch = 10;
  const bool params = dw || db;
  Tensor partial = Tensor::empty({chunks * C * kPitch}, dtype_of<T>());  // (chunk, c, 9 taps + bias)
  T* pp = partial.data<T>();
  const int64_t xq_elems = dw ? p.xq_elems() : 0, tmp_elems = dx && S == 2 ? 2 * p.plane : 0;
  const int64_t slot = xq_elems + p.gplane + tmp_elems;
  const int workers = worker_count(tasks, 18 * g.N * C * g.HWo() * ((dx ? 1 : 0) + (dw ? 1 : 0)));
  const bool stream = g.N * C * g.HW() * int64_t(sizeof(T)) >= simd::kStreamBytes;
  Tensor scratch = Tensor::empty({workers * slot}, dtype_of<T>());
  T* sp = scratch.data<T>();
  run_workers(workers, tasks, [&](int wk, int64_t t0, int64_t t1) {
    T *xq = sp + wk * slot, *gq = xq + xq_elems, *tmp = gq + p.gplane;
    std::fill(xq, xq + slot, T(0));
    for (int64_t t = t0; t < t1; ++t) {
      const int64_t ch = t / cblocks, cb = t % cblocks;
      const int64_t c0 = C * cb / cblocks, c1 = C * (cb + 1) / cblocks;
      if (params) std::fill(pp + (ch * C + c0) * kPitch, pp + (ch * C + c1) * kPitch, T(0));
      for (int64_t n = g.N * ch / chunks; n < g.N * (ch + 1) / chunks; ++n) {
        for (int64_t c = c0; c < c1; ++c) {
          const int64_t plane = n * C + c;
          // The next plane's x is a new 4 KiB page (32x32): fetch it while this one computes.
          if (dw && (c + 1 < c1 || n + 1 < g.N * (ch + 1) / chunks)) {
            const int64_t next = c + 1 < c1 ? plane + 1 : (n + 1) * C + c0;
            simd::prefetch(x + next * g.HW(), g.HW());
            simd::prefetch(gy + next * g.HWo(), g.HWo());
          }
          dw_pack_gy(gy + plane * g.HWo(), gq, p);
          if (dw) dw_pack_x(x + plane * g.HW(), xq, p);
          if (params) dw_param_grad_plane<S>(dw ? xq : nullptr, gq, pp + (ch * C + c) * kPitch, p);
          if (dx) dw_input_grad_plane<S>(gq, w + c * 9, tmp, dx + plane * g.HW(), fresh, stream, p);
        }
      }
    }
    if (stream) simd::stream_fence();
  });
  if (!params) return;
  // Partial (chunk, c, i) -> dw[c·9 + i] (i < 9) or db[c] (i = 9), summed over chunks in order.
  for (int64_t c = 0; c < C; ++c) {
    for (int64_t i = 0; i < kPitch; ++i) {
      T* dst = i < 9 ? (dw ? dw + c * 9 + i : nullptr) : db ? db + c : nullptr;
      if (!dst) continue;
      T s = 0;
      for (int64_t ch = 0; ch < chunks; ++ch) s += pp[(ch * C + c) * kPitch + i];
      *dst += s;
    }
  }
}

// -------------------------------------------------------------------------------------------- node

struct Conv2dNode : Node {
  ConvGeom g;
  Tensor x, w;  // contiguous; x is kept only when w needs a gradient, w only when x does
  explicit Conv2dNode(const ConvGeom& geom) : g(geom) {}
  const char* name() const override { return "conv2d"; }
  void backward(const Tensor& gy) override {
    const Tensor &xin = inputs[0], &win = inputs[1], &bin = inputs[2];
    bool fresh = false;
    Tensor dx = xin.requires_grad() ? grad_target(xin, fresh) : Tensor();
    Tensor dw = win.requires_grad() ? grad_buffer(win) : Tensor();
    Tensor db = bin.defined() && bin.requires_grad() ? grad_buffer(bin) : Tensor();
    if (!dx.defined() && !dw.defined() && !db.defined()) return;
    WM_DISPATCH(gy.dtype(), T, {
      T* dxp = dx.defined() ? dx.data<T>() : nullptr;
      T* dwp = dw.defined() ? dw.data<T>() : nullptr;
      T* dbp = db.defined() ? db.data<T>() : nullptr;
      const T* xp = x.defined() ? x.data<T>() : nullptr;
      const T* wp = w.defined() ? w.data<T>() : nullptr;
      assert((!dxp || wp) && (!dwp || xp));
      if (g.depthwise3x3() && g.sh == 1)
        dw_backward<1, T>(xp, wp, gy.data<T>(), dxp, fresh, dwp, dbp, g);
      else if (g.depthwise3x3())
        dw_backward<2, T>(xp, wp, gy.data<T>(), dxp, fresh, dwp, dbp, g);
      else
        conv_backward<T>(xp, wp, gy.data<T>(), dxp, fresh, dwp, dbp, g);
    });
  }
};

std::string pair_str(int64_t a, int64_t b) { return "(" + std::to_string(a) + "," + std::to_string(b) + ")"; }

}  // namespace

Tensor conv2d(const Tensor& x, const Tensor& w, const Tensor& bias, int stride, int padding, int groups) {
  return conv2d(x, w, bias, stride, stride, padding, padding, groups);
}

Tensor conv2d(const Tensor& x, const Tensor& w, const Tensor& bias, int stride_h, int stride_w, int pad_h,
              int pad_w, int groups) {
  if (!x.defined() || !w.defined()) throw std::invalid_argument("conv2d: input and weight must be defined");
  if (x.dim() != 4)
    throw std::invalid_argument("conv2d: input must be 4-D (N,C,H,W), got " + x.shape().str());
  if (w.dim() != 4)
    throw std::invalid_argument("conv2d: weight must be 4-D (C_out,C_in/groups,kH,kW), got " +
                                w.shape().str());
  check_same_dtype(x, w, "conv2d");
  if (groups < 1) throw std::invalid_argument("conv2d: groups must be >= 1, got " + std::to_string(groups));
  if (stride_h < 1 || stride_w < 1 || pad_h < 0 || pad_w < 0)
    throw std::invalid_argument("conv2d: stride " + pair_str(stride_h, stride_w) +
                                " must be >= 1 and padding " + pair_str(pad_h, pad_w) + " >= 0");
  const int64_t C_in = x.size(1), C_out = w.size(0);
  if (w.size(1) * groups != C_in)
    throw std::invalid_argument("conv2d: input " + x.shape().str() + " has " + std::to_string(C_in) +
                                " channels, weight " + w.shape().str() + " expects " +
                                std::to_string(w.size(1) * groups) + " (groups " + std::to_string(groups) +
                                ")");
  if (C_out % groups != 0)
    throw std::invalid_argument("conv2d: weight " + w.shape().str() + " has " + std::to_string(C_out) +
                                " output channels, not divisible by groups " + std::to_string(groups) +
                                " (input " + x.shape().str() + ")");
  if (bias.defined()) {
    check_same_dtype(x, bias, "conv2d");
    if (bias.dim() != 1 || bias.size(0) != C_out)
      throw std::invalid_argument("conv2d: bias " + bias.shape().str() + " does not match weight " +
                                  w.shape().str() + ": expected (" + std::to_string(C_out) + ",)");
  }
  ConvGeom g{};
  g.N = x.size(0), g.C_in = C_in, g.H = x.size(2), g.W = x.size(3);
  g.C_out = C_out, g.kH = w.size(2), g.kW = w.size(3);
  g.sh = stride_h, g.sw = stride_w, g.ph = pad_h, g.pw = pad_w, g.groups = groups;
  if (g.kH < 1 || g.kW < 1 || g.H + 2 * g.ph < g.kH || g.W + 2 * g.pw < g.kW)
    throw std::invalid_argument("conv2d: input " + x.shape().str() + " padded by " + pair_str(pad_h, pad_w) +
                                " is smaller than the kernel of weight " + w.shape().str());
  g.Ho = (g.H + 2 * g.ph - g.kH) / g.sh + 1;
  g.Wo = (g.W + 2 * g.pw - g.kW) / g.sw + 1;

  Tensor xc, wc, bc;
  {
    NoGradGuard ng;
    xc = x.contiguous(), wc = w.contiguous();
    if (bias.defined()) bc = bias.contiguous();
  }
  Tensor y = Tensor::empty({g.N, g.C_out, g.Ho, g.Wo}, x.dtype());
  if (y.numel() > 0) {
    WM_DISPATCH(x.dtype(), T, {
      const T* bp = bc.defined() ? bc.data<T>() : nullptr;
      if (g.depthwise3x3() && g.sh == 1)
        dw_forward<1, T>(xc.data<T>(), wc.data<T>(), bp, y.data<T>(), g);
      else if (g.depthwise3x3())
        dw_forward<2, T>(xc.data<T>(), wc.data<T>(), bp, y.data<T>(), g);
      else
        conv_forward<T>(xc.data<T>(), wc.data<T>(), bp, y.data<T>(), g);
    });
  }
  if (auto* node = record<Conv2dNode>(y, {x, w, bias}, g)) {
    if (w.requires_grad()) node->x = xc.detach();
    if (x.requires_grad()) node->w = wc.detach();
  }
  return y;
}

}  // namespace wm
