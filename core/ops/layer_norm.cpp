// Layer norm: forward and backward side by side. Each row of C values is normalized independently, so both
// directions parallelize over rows; the row stays in L1 between the statistic and the output passes.
#include "core/ops/layer_norm.h"

#ifdef __AVX512F__
#include <immintrin.h>
#endif

#include <cmath>
#include <stdexcept>
#include <type_traits>
#include <utility>

#include "core/autograd.h"
#include "core/parallel.h"

// GCC 12's AVX-512 headers trip -W(maybe-)uninitialized on the self-initialized _mm512_undefined_*()
// placeholder inside the shuffle and reduce intrinsics; the warning is spurious.
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic ignored "-Wuninitialized"
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#endif

namespace wm {

namespace {

constexpr int64_t kW = 16;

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
[[maybe_unused]] inline T lane_max(const T* x) {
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

// Σ f(c) over [0, n): two kW-lane accumulators (independent FMA chains), then a tree over the lanes.
template <class T, class F>
inline T row_sum(int64_t n, F&& f) {
  T a[kW] = {}, b[kW] = {};
  int64_t c = 0;
  for (; c + 2 * kW <= n; c += 2 * kW) {
    WM_SIMD
    for (int64_t l = 0; l < kW; ++l) {
      a[l] += f(c + l);
      b[l] += f(c + kW + l);
    }
  }
  for (; c + kW <= n; c += kW) {
    WM_SIMD
    for (int64_t l = 0; l < kW; ++l) a[l] += f(c + l);
  }
  T tail = 0;
  for (; c < n; ++c) tail += f(c);
  WM_SIMD
  for (int64_t l = 0; l < kW; ++l) a[l] += b[l];
  return lane_sum(a) + tail;
}

// (Σ f(c), Σ h(c)) over [0, n) in one sweep, two accumulators each.
template <class T, class F, class H>
inline std::pair<T, T> row_sum2(int64_t n, F&& f, H&& h) {
  T a0[kW] = {}, a1[kW] = {}, b0[kW] = {}, b1[kW] = {};
  int64_t c = 0;
  for (; c + 2 * kW <= n; c += 2 * kW) {
    WM_SIMD
    for (int64_t l = 0; l < kW; ++l) {
      a0[l] += f(c + l);
      a1[l] += f(c + kW + l);
      b0[l] += h(c + l);
      b1[l] += h(c + kW + l);
    }
  }
  for (; c + kW <= n; c += kW) {
    WM_SIMD
    for (int64_t l = 0; l < kW; ++l) {
      a0[l] += f(c + l);
      b0[l] += h(c + l);
    }
  }
  T ta = 0, tb = 0;
  for (; c < n; ++c) ta += f(c), tb += h(c);
  WM_SIMD
  for (int64_t l = 0; l < kW; ++l) a0[l] += a1[l], b0[l] += b1[l];
  return {lane_sum(a0) + ta, lane_sum(b0) + tb};
}

// Calls f(std::bool_constant<flags>...): runtime flags to compile-time kernel variants.
template <class F>
inline void with_flags(F&& f) {
  f();
}
template <class F, class... Rest>
inline void with_flags(F&& f, bool first, Rest... rest) {
  if (first)
    with_flags([&](auto... c) { f(std::true_type{}, c...); }, rest...);
  else
    with_flags([&](auto... c) { f(std::false_type{}, c...); }, rest...);
}

// Rows per chunk of the weight/bias gradient reduction. Depends only on the row count, so the partial sums
// (and their fixed-order combination) are the same for every thread count.
int64_t rows_per_chunk(int64_t rows) { return std::max<int64_t>(16, (rows + 63) / 64); }

// ------------------------------------------------------------------------------------------- forward

// x (N,C) rows [r0, r1), w/b (C,) -> y (N,C), mean/rstd (N,). Two sweeps over the row (mean, then the
// centered sum of squares) avoid the cancellation of sum(x²) - n·mean², while the row is read from memory
// once.
template <class T, bool kWeight, bool kBias>
void forward_rows(const T* x, const T* w, const T* b, T* y, T* mean, T* rstd, int64_t r0, int64_t r1,
                  int64_t C, T eps) {
  const T inv_c = T(1) / T(C);
  for (int64_t r = r0; r < r1; ++r) {
    const T* xr = x + r * C;
    T* yr = y + r * C;
    const T mu = row_sum<T>(C, [&](int64_t c) { return xr[c]; }) * inv_c;
    const T v = row_sum<T>(C, [&](int64_t c) {
      const T d = xr[c] - mu;
      return d * d;
    });
    const T rs = T(1) / std::sqrt(v * inv_c + eps);
    WM_SIMD
    for (int64_t c = 0; c < C; ++c) {
      T o = (xr[c] - mu) * rs;
      if constexpr (kWeight) o *= w[c];
      if constexpr (kBias) o += b[c];
      yr[c] = o;
    }
    if (mean) mean[r] = mu, rstd[r] = rs;
  }
}

template <class T>
void forward(const T* x, const T* w, const T* b, T* y, T* mean, T* rstd, int64_t N, int64_t C, T eps) {
  parallel_for(N, 8 * N * C, [&](int64_t r0, int64_t r1) {
    if (w && b)
      forward_rows<T, true, true>(x, w, b, y, mean, rstd, r0, r1, C, eps);
    else if (w)
      forward_rows<T, true, false>(x, w, b, y, mean, rstd, r0, r1, C, eps);
    else if (b)
      forward_rows<T, false, true>(x, w, b, y, mean, rstd, r0, r1, C, eps);
    else
      forward_rows<T, false, false>(x, w, b, y, mean, rstd, r0, r1, C, eps);
  });
}

// ------------------------------------------------------------------------------------------- backward

// g, x (N,C) rows [r0, r1), mean/rstd (N,), w (C,). With x̂ = (x - mean)·rstd and ĝ = g·w (ĝ = g without
// weight):
//   dx += rstd · (ĝ - mean(ĝ) - x̂ · mean(ĝ·x̂))            (kDx; = instead of += with kAssign)
//   pw += Σ_rows g·x̂,  pb += Σ_rows g                     (kParams: this chunk's partial sums, (C,) each)
// One pass for the two row means, one for everything else.
template <class T, bool kWeight, bool kDx, bool kAssign, bool kParams>
void backward_rows(const T* g, const T* x, const T* mean, const T* rstd, const T* w, T* dx, T* pw, T* pb,
                   int64_t r0, int64_t r1, int64_t C) {
  const T inv_c = T(1) / T(C);
  for (int64_t r = r0; r < r1; ++r) {
    const T *gr = g + r * C, *xr = x + r * C;
    const T mu = mean[r], rs = rstd[r];
    auto ghat = [&](int64_t c) { return kWeight ? gr[c] * w[c] : gr[c]; };
    T a = 0, bb = 0;
    if constexpr (kDx) {
      const auto [sg, sgx] = row_sum2<T>(C, ghat, [&](int64_t c) { return ghat(c) * ((xr[c] - mu) * rs); });
      a = sg * inv_c, bb = sgx * inv_c;
    }
    T* dr = dx + r * C;
    WM_SIMD
    for (int64_t c = 0; c < C; ++c) {
      const T xh = (xr[c] - mu) * rs;
      if constexpr (kDx) {
        const T d = rs * (ghat(c) - a - xh * bb);
        dr[c] = kAssign ? d : dr[c] + d;
      }
      if constexpr (kParams) {
        pw[c] += gr[c] * xh;
        pb[c] += gr[c];
      }
    }
  }
}

struct LayerNormNode : Node {
  Tensor x;      // contiguous input, (N,C)
  Tensor stats;  // (2,N): mean, rstd
  const char* name() const override { return "layer_norm"; }

  void backward(const Tensor& g_in) override {
    const Tensor &xin = inputs[0], &w = inputs[1], &b = inputs[2];
    const bool need_dx = xin.requires_grad();
    const bool need_dw = w.defined() && w.requires_grad();
    const bool need_db = b.defined() && b.requires_grad();
    Tensor g, wc;
    {
      NoGradGuard ng;
      g = g_in.contiguous();
      if (w.defined()) wc = w.contiguous();
    }
    const int64_t C = x.shape().back(), N = C ? x.numel() / C : 0;
    if (N == 0) return;
    WM_DISPATCH(g.dtype(), T, {
      const T *gp = g.data<T>(), *xp = x.data<T>(), *mp = stats.data<T>(), *rp = mp + N;
      const T* wp = wc.defined() ? wc.data<T>() : nullptr;
      bool fresh = false;
      T* dxp = need_dx ? grad_target(xin, fresh).data<T>() : nullptr;
      const int64_t rpc = rows_per_chunk(N), chunks = (N + rpc - 1) / rpc;
      Tensor partial;  // (chunks, 2, C): per chunk Σ g·x̂ and Σ g
      T* pp = nullptr;
      if (need_dw || need_db) {
        partial = Tensor::zeros({chunks, 2, C}, g.dtype());
        pp = partial.data<T>();
      }
      parallel_for(chunks, 12 * N * C, [&](int64_t c0, int64_t c1) {
        for (int64_t ch = c0; ch < c1; ++ch) {
          const int64_t r0 = ch * rpc, r1 = std::min(N, r0 + rpc);
          T* pw = pp ? pp + ch * 2 * C : nullptr;
          T* pb = pp ? pp + ch * 2 * C + C : nullptr;
          with_flags(
              [&](auto kw, auto kdx, auto kassign, auto kparams) {
                backward_rows<T, decltype(kw)::value, decltype(kdx)::value, decltype(kassign)::value,
                              decltype(kparams)::value>(gp, xp, mp, rp, wp, dxp, pw, pb, r0, r1, C);
              },
              wp != nullptr, dxp != nullptr, fresh, pp != nullptr);
        }
      });
      if (pp) {
        // Chunk partials are combined in chunk order into chunk 0, then added to the gradients once.
        for (int64_t ch = 1; ch < chunks; ++ch) {
          const T* src = pp + ch * 2 * C;
          WM_SIMD
          for (int64_t c = 0; c < 2 * C; ++c) pp[c] += src[c];
        }
        if (need_dw) {
          T* dw = grad_buffer(w).data<T>();
          WM_SIMD
          for (int64_t c = 0; c < C; ++c) dw[c] += pp[c];
        }
        if (need_db) {
          T* db = grad_buffer(b).data<T>();
          WM_SIMD
          for (int64_t c = 0; c < C; ++c) db[c] += pp[C + c];
        }
      }
    });
  }
};

void check_affine(const Tensor& x, const Tensor& p, const char* what) {
  if (!p.defined()) return;
  const int64_t C = x.shape().back();
  if (p.dim() != 1 || p.size(0) != C)
    throw std::invalid_argument(std::string("layer_norm: ") + what + " " + p.shape().str() +
                                " does not match the last dimension of input " + x.shape().str() +
                                " (expected (" + std::to_string(C) + ",))");
  if (p.dtype() != x.dtype())
    throw std::invalid_argument(std::string("layer_norm: ") + what + " " + p.str() + " and input " + x.str() +
                                " have different dtypes");
}

}  // namespace

Tensor layer_norm(const Tensor& x_in, const Tensor& weight, const Tensor& bias, double eps) {
  if (x_in.dim() < 1) throw std::invalid_argument("layer_norm: input " + x_in.str() + " has no dimensions");
  check_affine(x_in, weight, "weight");
  check_affine(x_in, bias, "bias");
  const bool save = needs_history({&x_in, &weight, &bias});
  Tensor x, w, b;
  {
    NoGradGuard ng;
    x = x_in.contiguous();
    if (weight.defined()) w = weight.contiguous();
    if (bias.defined()) b = bias.contiguous();
  }
  const int64_t C = x.shape().back(), N = C ? x.numel() / C : 0;
  Tensor y = Tensor::empty(x.shape(), x.dtype());
  Tensor stats = save ? Tensor::empty({2, N}, x.dtype()) : Tensor();
  WM_DISPATCH(x.dtype(), T, {
    T* mp = save ? stats.data<T>() : nullptr;
    forward<T>(x.data<T>(), w.defined() ? w.data<T>() : nullptr, b.defined() ? b.data<T>() : nullptr,
               y.data<T>(), mp, mp ? mp + N : nullptr, N, C, T(eps));
  });
  if (auto* node = record<LayerNormNode>(y, {x_in, weight, bias})) {
    node->x = x.detach();
    node->stats = stats;
  }
  return y;
}

}  // namespace wm
