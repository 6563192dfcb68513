// Group normalization, alone and fused with the GELU that follows it in the visual adapter: forward and
// backward side by side. x is viewed as (N, G, C/G, S) with S the product of the trailing dims; one task
// per (sample, group), whose C/G·S elements are contiguous and stay in cache across the passes. Forward
// saves mean and rstd per (sample, group); backward recomputes x̂ (and, fused, the GELU input) from x,
// kept alive by the graph anyway, rather than saving a second activation-sized tensor. The fused op
// exists because at the adapter's sizes both layers are bound by memory traffic: fused, the normalized
// tensor and its gradient never reach DRAM.
#include "core/ops/group_norm.h"

#include <cassert>
#include <cmath>
#include <string>

#include "core/autograd.h"
#include "core/parallel.h"
#include "core/simd_math.h"

namespace wm {

namespace {

struct GnGeom {
  int64_t N, C, S, G;
  int64_t Cg() const { return C / G; }
  int64_t M() const { return Cg() * S; }  // elements per (sample, group)
};

// x (N,C,S), w, b (C) or null -> y (N,C,S), mean, rstd (N,G); y = gelu(GN(x)) when Gelu.
template <bool Gelu, class T>
void gn_forward(const T* x, const T* w, const T* b, T* y, T* mean, T* rstd, const GnGeom& g, T eps) {
  const int64_t Cg = g.Cg(), S = g.S, M = g.M();
  // Large outputs go through a per-thread row in L1 and are streamed out (simd::kStreamBytes).
  const bool stream = g.N * g.C * S * int64_t(sizeof(T)) >= simd::kStreamBytes;
  Tensor rows_t = Tensor::empty({stream ? max_threads() * S : 1}, dtype_of<T>());
  parallel_for_dynamic(g.N * g.G, 6 * g.N * g.C * S, [&](int64_t t0, int64_t t1) {
    T* row = stream ? rows_t.template data<T>() + omp_get_thread_num() * S : nullptr;
    for (int64_t t = t0; t < t1; ++t) {
      const T* xg = x + t * M;  // (n·C + grp·Cg)·S with t = n·G + grp
      // Statistics accumulate in double: a float sum of thousands of same-sign values drifts by many
      // ulps of the mean, which shifts every x̂ of the group. Two passes (mean, then squared deviations)
      // avoid the cancellation of E[x²] − E[x]².
      double s = 0;
#pragma omp simd reduction(+ : s)
      for (int64_t i = 0; i < M; ++i) s += double(xg[i]);
      const double mu_d = s / double(M);
      double v = 0;
#pragma omp simd reduction(+ : v)
      for (int64_t i = 0; i < M; ++i) {
        const double d = double(xg[i]) - mu_d;
        v += d * d;
      }
      const T mu = T(mu_d), r = T(1.0 / std::sqrt(v / double(M) + double(eps)));
      mean[t] = mu, rstd[t] = r;
      const int64_t c0 = (t % g.G) * Cg;
      for (int64_t cc = 0; cc < Cg; ++cc) {
        const T a = w ? r * w[c0 + cc] : r;
        const T shift = (b ? b[c0 + cc] : T(0)) - mu * a;
        const T* xr = xg + cc * S;
        T* yr = y + t * M + cc * S;
        T* out = stream ? row : yr;
        WM_SIMD
        for (int64_t i = 0; i < S; ++i) out[i] = xr[i] * a + shift;
        // In place while the row is in L1; the same two steps as group_norm followed by gelu.
        if constexpr (Gelu) simd::gelu(out, out, S);
        if (stream) simd::stream_copy(row, yr, S);
      }
    }
    if (stream) simd::stream_fence();
  });
}

// gy, x (N,C,S), mean, rstd (N,G), w (C) or null -> dx (N,C,S) (+= unless `fresh`: then =), dw, db (C)
// +=; outputs may be null. With x̂ = (x − mean)·rstd and per-group means over its M elements:
//   dx = rstd·(gy·w − mean(gy·w) − x̂·mean(gy·w·x̂)),  dw = Σ gy·x̂,  db = Σ gy
// Fused (Gelu), gy is first replaced by gy·gelu'(x̂·w + b), computed per task into a per-thread scratch
// of M elements that stays in cache for the two passes that read it.
// Per-(sample, channel) sums go to scratch and are reduced over samples in order (deterministic).
template <bool Gelu, class T>
void gn_backward(const T* x, const T* w, const T* b, const T* mean, const T* rstd, const T* gy, T* dx,
                 bool fresh, T* dw, T* db, const GnGeom& g) {
  const int64_t Cg = g.Cg(), S = g.S, M = g.M();
  Tensor sums_t = Tensor::empty({g.N, g.C, 2}, dtype_of<T>());  // Σ gy, Σ gy·x̂
  T* sums = sums_t.data<T>();
  Tensor pre_t;  // (threads, M): the fused op's gy·gelu'
  if constexpr (Gelu) pre_t = Tensor::empty({max_threads(), M}, dtype_of<T>());
  // A fresh fused dx is staged in `pre` and streamed out (simd::kStreamBytes).
  const bool stream = Gelu && g.N * g.C * S * int64_t(sizeof(T)) >= simd::kStreamBytes;
  parallel_for_dynamic(g.N * g.G, (Gelu ? 40 : 8) * g.N * g.C * S, [&](int64_t t0, int64_t t1) {
    T* pre = Gelu ? pre_t.template data<T>() + omp_get_thread_num() * M : nullptr;
    for (int64_t t = t0; t < t1; ++t) {
      const T mu = mean[t], r = rstd[t];
      const int64_t n = t / g.G, c0 = (t % g.G) * Cg;
      const T* gt = gy + t * M;
      if constexpr (Gelu) {
        // The same pre-activation as the forward computed, so gelu' is taken where gelu was.
        for (int64_t cc = 0; cc < Cg; ++cc) {
          // Each row is a new 4 KiB page (at the adapter's 32x32) of two interleaved streams, on which
          // the hardware prefetcher has to retrain: fetch the next rows (the next task's first ones after
          // the last channel) while this one computes.
          if (t + 1 < t1 || cc + 1 < Cg) {
            simd::prefetch(x + t * M + (cc + 1) * S, S);
            simd::prefetch(gy + t * M + (cc + 1) * S, S);
          }
          const T a = w ? r * w[c0 + cc] : r;
          const T shift = (b ? b[c0 + cc] : T(0)) - mu * a;
          const T *gr = gy + t * M + cc * S, *xr = x + t * M + cc * S;
          T* pr = pre + cc * S;
          WM_SIMD
          for (int64_t i = 0; i < S; ++i) pr[i] = xr[i] * a + shift;
          simd::gelu_grad(pr, gr, pr, S, false);
        }
        gt = pre;
      }
      T A = 0, B = 0;  // Σ w·gy and Σ w·gy·x̂ over the group
      for (int64_t cc = 0; cc < Cg; ++cc) {
        const T *gr = gt + cc * S, *xr = x + t * M + cc * S;
        double d1 = 0, d2 = 0;  // double, as the forward statistics
#pragma omp simd reduction(+ : d1, d2)
        for (int64_t i = 0; i < S; ++i) {
          d1 += double(gr[i]);
          d2 += double(gr[i]) * double(xr[i] - mu);
        }
        const T s1 = T(d1), s2 = T(d2 * double(r));
        T* out = sums + (n * g.C + c0 + cc) * 2;
        out[0] = s1, out[1] = s2;
        const T wc = w ? w[c0 + cc] : T(1);
        A += wc * s1, B += wc * s2;
      }
      if (!dx) continue;
      A /= T(M), B /= T(M);
      // dx = (r·w)·gy − (r²·B)·x + (r²·B·mean − r·A): one fused multiply-add sweep per channel.
      const T beta = r * r * B, delta = beta * mu - r * A;
      for (int64_t cc = 0; cc < Cg; ++cc) {
        const T alpha = r * (w ? w[c0 + cc] : T(1));
        const T *gr = gt + cc * S, *xr = x + t * M + cc * S;
        T* dr = dx + t * M + cc * S;
        if (fresh && stream) {
          // The row of `pre` has been read for the last time: overwrite it, then stream it out.
          T* pr = pre + cc * S;
          WM_SIMD
          for (int64_t i = 0; i < S; ++i) pr[i] = alpha * pr[i] - beta * xr[i] + delta;
          simd::stream_copy(pr, dr, S);
        } else if (fresh) {
          WM_SIMD
          for (int64_t i = 0; i < S; ++i) dr[i] = alpha * gr[i] - beta * xr[i] + delta;
        } else {
          WM_SIMD
          for (int64_t i = 0; i < S; ++i) dr[i] += alpha * gr[i] - beta * xr[i] + delta;
        }
      }
    }
    if (stream) simd::stream_fence();
  });
  if (!dw && !db) return;
  parallel_for(g.C, 2 * g.N * g.C, [&](int64_t c0, int64_t c1) {
    for (int64_t c = c0; c < c1; ++c) {
      T s1 = 0, s2 = 0;
      for (int64_t n = 0; n < g.N; ++n) {
        s1 += sums[(n * g.C + c) * 2];
        s2 += sums[(n * g.C + c) * 2 + 1];
      }
      if (db) db[c] += s1;
      if (dw) dw[c] += s2;
    }
  });
}

template <bool Gelu>
struct GroupNormNode : Node {
  GnGeom g;
  Tensor x, w, b, mean, rstd;  // contiguous input, weight (and bias when fused); per-(sample, group) stats
  explicit GroupNormNode(const GnGeom& geom) : g(geom) {}
  const char* name() const override { return Gelu ? "group_norm_gelu" : "group_norm"; }
  void backward(const Tensor& gy) override {
    const Tensor &xin = inputs[0], &win = inputs[1], &bin = inputs[2];
    bool fresh = false;
    Tensor dx = xin.requires_grad() ? grad_target(xin, fresh) : Tensor();
    Tensor dw = win.defined() && win.requires_grad() ? grad_buffer(win) : Tensor();
    Tensor db = bin.defined() && bin.requires_grad() ? grad_buffer(bin) : Tensor();
    WM_DISPATCH(gy.dtype(), T, {
      gn_backward<Gelu, T>(x.data<T>(), w.defined() ? w.data<T>() : nullptr,
                           b.defined() ? b.data<T>() : nullptr, mean.data<T>(), rstd.data<T>(), gy.data<T>(),
                           dx.defined() ? dx.data<T>() : nullptr, fresh,
                           dw.defined() ? dw.data<T>() : nullptr, db.defined() ? db.data<T>() : nullptr, g);
    });
  }
};

template <bool Gelu>
Tensor group_norm_impl(const Tensor& x, int groups, const Tensor& weight, const Tensor& bias, double eps) {
  const char* op = Gelu ? "group_norm_gelu" : "group_norm";
  if (!x.defined()) throw std::invalid_argument(std::string(op) + ": input is undefined");
  if (x.dim() < 2)
    throw std::invalid_argument(std::string(op) + ": input must be (N,C,*), got " + x.shape().str());
  const int64_t C = x.size(1);
  if (groups < 1 || C % groups != 0)
    throw std::invalid_argument(std::string(op) + ": input " + x.shape().str() + " has " + std::to_string(C) +
                                " channels, not divisible by groups " + std::to_string(groups));
  for (const Tensor* p : {&weight, &bias}) {
    if (!p->defined()) continue;
    check_same_dtype(x, *p, op);
    if (p->dim() != 1 || p->size(0) != C)
      throw std::invalid_argument(std::string(op) + ": " + (p == &weight ? "weight " : "bias ") +
                                  p->shape().str() + " does not match input " + x.shape().str() +
                                  ": expected (" + std::to_string(C) + ",)");
  }
  if (!(eps > 0)) throw std::invalid_argument(std::string(op) + ": eps must be positive");
  const int64_t N = x.size(0);
  GnGeom g{N, C, N * C > 0 ? x.numel() / (N * C) : 0, groups};
  Tensor xc, wc, bc;
  {
    NoGradGuard ng;
    xc = x.contiguous();
    if (weight.defined()) wc = weight.contiguous();
    if (bias.defined()) bc = bias.contiguous();
  }
  Tensor y = Tensor::empty(x.shape(), x.dtype());
  Tensor mean = Tensor::empty({N, groups}, x.dtype()), rstd = Tensor::empty({N, groups}, x.dtype());
  WM_DISPATCH(x.dtype(), T, {
    gn_forward<Gelu, T>(xc.data<T>(), wc.defined() ? wc.data<T>() : nullptr,
                        bc.defined() ? bc.data<T>() : nullptr, y.data<T>(), mean.data<T>(), rstd.data<T>(), g,
                        T(eps));
  });
  if (auto* node = record<GroupNormNode<Gelu>>(y, {x, weight, bias}, g)) {
    node->x = xc.detach();
    if (wc.defined()) node->w = wc.detach();
    // The fused backward recomputes the GELU input x̂·w + b, so it needs the bias too.
    if (Gelu && bc.defined()) node->b = bc.detach();
    node->mean = mean, node->rstd = rstd;
  }
  return y;
}

}  // namespace

Tensor group_norm(const Tensor& x, int groups, const Tensor& weight, const Tensor& bias, double eps) {
  return group_norm_impl<false>(x, groups, weight, bias, eps);
}

Tensor group_norm_gelu(const Tensor& x, int groups, const Tensor& weight, const Tensor& bias, double eps) {
  return group_norm_impl<true>(x, groups, weight, bias, eps);
}

}  // namespace wm
