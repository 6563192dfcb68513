// Softmax and log-softmax: forward and backward side by side. The tensor is viewed as (O,D,I) with D the
// softmax dimension. With I == 1 each row of D values is contiguous and the loops vectorize along D;
// otherwise a work item is a block of up to kLanes neighbouring inner positions, vectorized along I, whose
// running maxima and sums live in stack arrays.
#include "core/ops/softmax.h"

#ifdef __AVX512F__
#include <immintrin.h>
#endif

#include <cmath>
#include <limits>
#include <stdexcept>
#include <type_traits>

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

constexpr int64_t kLanes = 64;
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

// Σ f(d) over [0, n) with kW-lane partial sums.
template <class T, class F>
inline T row_sum(int64_t n, F&& f) {
  T a[kW] = {};
  int64_t d = 0;
  for (; d + kW <= n; d += kW) {
    WM_SIMD
    for (int64_t l = 0; l < kW; ++l) a[l] += f(d + l);
  }
  T tail = 0;
  for (; d < n; ++d) tail += f(d);
  return lane_sum(a) + tail;
}

template <class T>
inline T row_max(int64_t n, const T* x) {
  T a[kW];
  for (int64_t l = 0; l < kW; ++l) a[l] = -std::numeric_limits<T>::infinity();
  int64_t d = 0;
  for (; d + kW <= n; d += kW) {
    WM_SIMD
    for (int64_t l = 0; l < kW; ++l) a[l] = x[d + l] > a[l] ? x[d + l] : a[l];
  }
  T m = lane_max(a);
  for (; d < n; ++d) m = x[d] > m ? x[d] : m;
  return m;
}

// exp(x - m) with an exact 0 for x = -inf (masked logits); the fast float exp would return its clamp value.
template <class T>
inline T shifted_exp(T x, T m) {
  return x == -std::numeric_limits<T>::infinity() ? T(0) : simd::exp(x - m);
}

struct Layout {
  int64_t O = 1, D = 1, I = 1;
  int64_t blocks() const { return I == 1 ? 1 : (I + kLanes - 1) / kLanes; }
  int64_t items() const { return O * blocks(); }
};

Layout layout_of(const Shape& s, int dim) {
  Layout l;
  for (int i = 0; i < s.size(); ++i) {
    if (i < dim) l.O *= s[i];
    if (i == dim) l.D = s[i];
    if (i > dim) l.I *= s[i];
  }
  return l;
}

// Calls f(offset, width) for each work item in [i0, i1): `offset` is the element offset of the item's first
// value, `width` the number of inner positions (0 for the contiguous-row case I == 1).
template <class F>
void for_items(const Layout& l, int64_t i0, int64_t i1, F&& f) {
  const int64_t nb = l.blocks();
  for (int64_t it = i0; it < i1; ++it) {
    const int64_t o = it / nb, blk = it % nb;
    if (l.I == 1)
      f(o * l.D, int64_t(0));
    else
      f(o * l.D * l.I + blk * kLanes, std::min(kLanes, l.I - blk * kLanes));
  }
}

// ------------------------------------------------------------------------------------------- forward

// x, y (D,) contiguous row.
template <class T, bool kLog>
void forward_row(const T* x, T* y, int64_t D) {
  const T m = row_max(D, x);
  if constexpr (kLog) {
    const T lse = m + std::log(row_sum<T>(D, [&](int64_t d) { return shifted_exp(x[d], m); }));
    WM_SIMD
    for (int64_t d = 0; d < D; ++d) y[d] = x[d] - lse;
  } else {
    const T inv = T(1) / row_sum<T>(D, [&](int64_t d) {
                    const T e = shifted_exp(x[d], m);
                    y[d] = e;
                    return e;
                  });
    WM_SIMD
    for (int64_t d = 0; d < D; ++d) y[d] *= inv;
  }
}

// x, y (D, I) with row stride I, columns [0, w), w <= kLanes.
template <class T, bool kLog>
void forward_block(const T* x, T* y, int64_t D, int64_t I, int64_t w) {
  T m[kLanes], s[kLanes];
  for (int64_t i = 0; i < w; ++i) m[i] = -std::numeric_limits<T>::infinity(), s[i] = 0;
  for (int64_t d = 0; d < D; ++d) {
    const T* xr = x + d * I;
    WM_SIMD
    for (int64_t i = 0; i < w; ++i) m[i] = xr[i] > m[i] ? xr[i] : m[i];
  }
  for (int64_t d = 0; d < D; ++d) {
    const T* xr = x + d * I;
    T* yr = y + d * I;
    WM_SIMD
    for (int64_t i = 0; i < w; ++i) {
      T e = shifted_exp(xr[i], m[i]);
      if constexpr (!kLog) yr[i] = e;
      s[i] += e;
    }
  }
  if constexpr (kLog) {
    for (int64_t i = 0; i < w; ++i) m[i] += std::log(s[i]);  // log-sum-exp
    for (int64_t d = 0; d < D; ++d) {
      const T* xr = x + d * I;
      T* yr = y + d * I;
      WM_SIMD
      for (int64_t i = 0; i < w; ++i) yr[i] = xr[i] - m[i];
    }
  } else {
    for (int64_t i = 0; i < w; ++i) s[i] = T(1) / s[i];
    for (int64_t d = 0; d < D; ++d) {
      T* yr = y + d * I;
      WM_SIMD
      for (int64_t i = 0; i < w; ++i) yr[i] *= s[i];
    }
  }
}

// ------------------------------------------------------------------------------------------- backward

// y, g, dx (D,) contiguous row.
//   softmax:     dx += y · (g - Σ g·y)
//   log-softmax: dx += g - exp(y) · Σ g
template <class T, bool kLog>
void backward_row(const T* y, const T* g, T* dx, int64_t D) {
  if constexpr (kLog) {
    const T s = row_sum<T>(D, [&](int64_t d) { return g[d]; });
    WM_SIMD
    for (int64_t d = 0; d < D; ++d) dx[d] += g[d] - simd::exp(y[d]) * s;
  } else {
    const T s = row_sum<T>(D, [&](int64_t d) { return g[d] * y[d]; });
    WM_SIMD
    for (int64_t d = 0; d < D; ++d) dx[d] += y[d] * (g[d] - s);
  }
}

// y, g, dx (D, I) with row stride I, columns [0, w).
template <class T, bool kLog>
void backward_block(const T* y, const T* g, T* dx, int64_t D, int64_t I, int64_t w) {
  T s[kLanes];
  for (int64_t i = 0; i < w; ++i) s[i] = 0;
  for (int64_t d = 0; d < D; ++d) {
    const T *yr = y + d * I, *gr = g + d * I;
    WM_SIMD
    for (int64_t i = 0; i < w; ++i) s[i] += kLog ? gr[i] : gr[i] * yr[i];
  }
  for (int64_t d = 0; d < D; ++d) {
    const T *yr = y + d * I, *gr = g + d * I;
    T* dr = dx + d * I;
    WM_SIMD
    for (int64_t i = 0; i < w; ++i) {
      if constexpr (kLog)
        dr[i] += gr[i] - simd::exp(yr[i]) * s[i];
      else
        dr[i] += yr[i] * (gr[i] - s[i]);
    }
  }
}

template <bool kLog>
struct SoftmaxNode : Node {
  Tensor y;  // contiguous output
  int dim;
  explicit SoftmaxNode(int d) : dim(d) {}
  const char* name() const override { return kLog ? "log_softmax" : "softmax"; }
  void backward(const Tensor& g_in) override {
    const Tensor& in = inputs[0];
    if (!in.requires_grad()) return;
    Tensor g;
    {
      NoGradGuard ng;
      g = g_in.contiguous();
    }
    const Layout l = layout_of(y.shape(), dim);
    Tensor dx = grad_buffer(in);
    WM_DISPATCH(g.dtype(), T, {
      const T *yp = y.data<T>(), *gp = g.data<T>();
      T* dp = dx.data<T>();
      parallel_for(l.items(), 10 * y.numel(), [&](int64_t i0, int64_t i1) {
        for_items(l, i0, i1, [&](int64_t off, int64_t w) {
          if (w == 0)
            backward_row<T, kLog>(yp + off, gp + off, dp + off, l.D);
          else
            backward_block<T, kLog>(yp + off, gp + off, dp + off, l.D, l.I, w);
        });
      });
    });
  }
};

template <bool kLog>
Tensor softmax_impl(const Tensor& x_in, int dim_in) {
  const char* op = kLog ? "log_softmax" : "softmax";
  const int dim = x_in.dim() == 0 ? (normalize_dim(dim_in, 1, op), 0) : normalize_dim(dim_in, x_in.dim(), op);
  Tensor x;
  {
    NoGradGuard ng;
    x = x_in.contiguous();
  }
  const Layout l = x.dim() == 0 ? Layout{} : layout_of(x.shape(), dim);
  Tensor y = Tensor::empty(x.shape(), x.dtype());
  WM_DISPATCH(x.dtype(), T, {
    const T* xp = x.data<T>();
    T* yp = y.data<T>();
    parallel_for(l.items(), 16 * x.numel(), [&](int64_t i0, int64_t i1) {
      for_items(l, i0, i1, [&](int64_t off, int64_t w) {
        if (w == 0)
          forward_row<T, kLog>(xp + off, yp + off, l.D);
        else
          forward_block<T, kLog>(xp + off, yp + off, l.D, l.I, w);
      });
    });
  });
  if (auto* node = record<SoftmaxNode<kLog>>(y, {x_in}, x.dim() == 0 ? 0 : dim)) node->y = y.detach();
  return y;
}

}  // namespace

Tensor softmax(const Tensor& x, int dim) { return softmax_impl<false>(x, dim); }
Tensor log_softmax(const Tensor& x, int dim) { return softmax_impl<true>(x, dim); }

}  // namespace wm
