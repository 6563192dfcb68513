// Adaptive average pooling: forward and backward side by side. Every (sample, channel) plane is an
// independent task. When the output size divides the input size the bins are uniform kh x kw blocks and
// the kernels sweep whole input rows; otherwise per-bin bounds (which may overlap) are precomputed.
#include "core/ops/pool.h"

#include <algorithm>
#include <cassert>
#include <string>
#include <vector>

#include "core/autograd.h"
#include "core/parallel.h"

namespace wm {

namespace {

struct PoolGeom {
  int64_t planes, H, W, Ho, Wo;
  bool uniform() const { return H % Ho == 0 && W % Wo == 0; }
};

// Bin i of `out` bins over `n`: [floor(i·n/out), ceil((i+1)·n/out)).
std::vector<int64_t> bin_starts(int64_t n, int64_t out) {
  std::vector<int64_t> s(out);
  for (int64_t i = 0; i < out; ++i) s[i] = i * n / out;
  return s;
}
std::vector<int64_t> bin_ends(int64_t n, int64_t out) {
  std::vector<int64_t> e(out);
  for (int64_t i = 0; i < out; ++i) e[i] = ((i + 1) * n + out - 1) / out;
  return e;
}

// x (planes,H,W) -> y (planes,Ho,Wo).
template <class T>
void pool_forward(const T* x, T* y, const PoolGeom& g) {
  const int64_t H = g.H, W = g.W, Ho = g.Ho, Wo = g.Wo;
  if (g.uniform()) {
    // Sum each bin's kh input rows with unit-stride vector adds, then the kw-wide groups of that sum.
    const int64_t kh = H / Ho, kw = W / Wo;
    const T inv = T(1) / T(kh * kw);
    parallel_for(g.planes, g.planes * H * W, [&](int64_t p0, int64_t p1) {
      std::vector<T> acc_row(W);  // one row per thread and call
      T* acc = acc_row.data();
      for (int64_t p = p0; p < p1; ++p) {
        const T* xp = x + p * H * W;
        T* yp = y + p * Ho * Wo;
        for (int64_t i = 0; i < Ho; ++i) {
          const T* row = xp + i * kh * W;
          WM_SIMD
          for (int64_t w = 0; w < W; ++w) acc[w] = row[w];
          for (int64_t h = 1; h < kh; ++h) {
            row += W;
            WM_SIMD
            for (int64_t w = 0; w < W; ++w) acc[w] += row[w];
          }
          for (int64_t j = 0; j < Wo; ++j) {
            T s = 0;
            for (int64_t q = 0; q < kw; ++q) s += acc[j * kw + q];
            yp[i * Wo + j] = s * inv;
          }
        }
      }
    });
    return;
  }
  const std::vector<int64_t> hs = bin_starts(H, Ho), he = bin_ends(H, Ho);
  const std::vector<int64_t> ws = bin_starts(W, Wo), we = bin_ends(W, Wo);
  parallel_for(g.planes, g.planes * H * W * 2, [&](int64_t p0, int64_t p1) {
    for (int64_t p = p0; p < p1; ++p) {
      const T* xp = x + p * H * W;
      T* yp = y + p * Ho * Wo;
      for (int64_t i = 0; i < Ho; ++i) {
        for (int64_t j = 0; j < Wo; ++j) {
          T s = 0;
          for (int64_t h = hs[i]; h < he[i]; ++h)
            for (int64_t w = ws[j]; w < we[j]; ++w) s += xp[h * W + w];
          yp[i * Wo + j] = s / T((he[i] - hs[i]) * (we[j] - ws[j]));
        }
      }
    }
  });
}

// gy (planes,Ho,Wo) -> dx (planes,H,W) +=: every input pixel receives gy / bin size from each bin that
// covers it (overlapping bins add, in bin order).
template <class T>
void pool_backward(const T* gy, T* dx, const PoolGeom& g) {
  const int64_t H = g.H, W = g.W, Ho = g.Ho, Wo = g.Wo;
  if (g.uniform()) {
    // Expand each gradient row to input width once, then add it to the bin's kh input rows.
    const int64_t kh = H / Ho, kw = W / Wo;
    const T inv = T(1) / T(kh * kw);
    parallel_for(g.planes, g.planes * H * W, [&](int64_t p0, int64_t p1) {
      std::vector<T> e_row(W);  // one row per thread and call
      T* e = e_row.data();
      for (int64_t p = p0; p < p1; ++p) {
        const T* gp = gy + p * Ho * Wo;
        T* dp = dx + p * H * W;
        for (int64_t i = 0; i < Ho; ++i) {
          for (int64_t j = 0; j < Wo; ++j)
            for (int64_t q = 0; q < kw; ++q) e[j * kw + q] = gp[i * Wo + j] * inv;
          for (int64_t h = i * kh; h < (i + 1) * kh; ++h) {
            T* row = dp + h * W;
            WM_SIMD
            for (int64_t w = 0; w < W; ++w) row[w] += e[w];
          }
        }
      }
    });
    return;
  }
  const std::vector<int64_t> hs = bin_starts(H, Ho), he = bin_ends(H, Ho);
  const std::vector<int64_t> ws = bin_starts(W, Wo), we = bin_ends(W, Wo);
  parallel_for(g.planes, g.planes * H * W * 2, [&](int64_t p0, int64_t p1) {
    for (int64_t p = p0; p < p1; ++p) {
      const T* gp = gy + p * Ho * Wo;
      T* dp = dx + p * H * W;
      for (int64_t i = 0; i < Ho; ++i) {
        for (int64_t j = 0; j < Wo; ++j) {
          const T v = gp[i * Wo + j] / T((he[i] - hs[i]) * (we[j] - ws[j]));
          for (int64_t h = hs[i]; h < he[i]; ++h)
            for (int64_t w = ws[j]; w < we[j]; ++w) dp[h * W + w] += v;
        }
      }
    }
  });
}

struct AdaptiveAvgPoolNode : Node {
  PoolGeom g;
  explicit AdaptiveAvgPoolNode(const PoolGeom& geom) : g(geom) {}
  const char* name() const override { return "adaptive_avg_pool2d"; }
  void backward(const Tensor& gy) override {
    if (!inputs[0].requires_grad()) return;
    Tensor dx = grad_buffer(inputs[0]);
    WM_DISPATCH(gy.dtype(), T, pool_backward<T>(gy.data<T>(), dx.data<T>(), g));
  }
};

}  // namespace

Tensor adaptive_avg_pool2d(const Tensor& x, int out_h, int out_w) {
  if (!x.defined()) throw std::invalid_argument("adaptive_avg_pool2d: input is undefined");
  if (x.dim() != 3 && x.dim() != 4)
    throw std::invalid_argument("adaptive_avg_pool2d: input must be (N,C,H,W) or (C,H,W), got " +
                                x.shape().str());
  const int64_t H = x.size(-2), W = x.size(-1);
  if (out_h < 1 || out_w < 1 || H < 1 || W < 1)
    throw std::invalid_argument("adaptive_avg_pool2d: output size (" + std::to_string(out_h) + "," +
                                std::to_string(out_w) + ") must be positive and the input " +
                                x.shape().str() + " non-empty in H and W");
  PoolGeom g{x.numel() / (H * W), H, W, out_h, out_w};
  Shape out_shape = x.shape();
  out_shape[x.dim() - 2] = out_h;
  out_shape[x.dim() - 1] = out_w;
  Tensor xc;
  {
    NoGradGuard ng;
    xc = x.contiguous();
  }
  Tensor y = Tensor::empty(out_shape, x.dtype());
  WM_DISPATCH(x.dtype(), T, pool_forward<T>(xc.data<T>(), y.data<T>(), g));
  record<AdaptiveAvgPoolNode>(y, {x}, g);
  return y;
}

}  // namespace wm
