#include "nn/inference/kernels.h"

#include <omp.h>

#include <algorithm>
#include <cassert>
#include <cmath>

#include "core/gemm.h"
#include "core/simd_math.h"

namespace wm::nn::inference {

void layer_norm(const float* x, int64_t M, int64_t C, const float* w, const float* b, float eps, float* y) {
  // x, y (M,C)
  for (int64_t r = 0; r < M; ++r) {
    const float* xr = x + r * C;
    float* yr = y + r * C;
    // Statistics in double, summed in SIMD lanes: a sequential double sum is one add per 4 cycles, which on
    // the runtime's 11–14-row stacks made these two loops a visible share of the model part.
    double s = 0;
#pragma omp simd reduction(+ : s)
    for (int64_t c = 0; c < C; ++c) s += xr[c];
    const double mean = s / double(C);
    double v = 0;
#pragma omp simd reduction(+ : v)
    for (int64_t c = 0; c < C; ++c) v += (xr[c] - mean) * (xr[c] - mean);
    const float mu = float(mean), inv = float(1.0 / std::sqrt(v / double(C) + double(eps)));
#pragma omp simd
    for (int64_t c = 0; c < C; ++c) yr[c] = (xr[c] - mu) * inv * w[c] + b[c];
  }
}

void gelu_inplace(float* x, int64_t n) { simd::gelu(x, x, n); }

void add_inplace(float* x, const float* y, int64_t n) {
#pragma omp simd
  for (int64_t i = 0; i < n; ++i) x[i] += y[i];
}

void self_attention(const float* qkv, int64_t L, int64_t D, int heads, bool causal, int64_t q_begin,
                    int64_t q_end, float* out, float* scores_base, int head_begin, int head_end) {
  // qkv (L,3D): q at column 0, k at D, v at 2D; out (q_end − q_begin, D)
  assert(heads > 0 && D % heads == 0 && 0 <= head_begin && head_begin <= head_end && head_end <= heads);
  const int64_t Dh = D / heads, row = 3 * D;
  const float scale = 1.0f / std::sqrt(float(Dh));
  for (int h = head_begin; h < head_end; ++h) {
    const int64_t off = int64_t(h) * Dh;
    float* scores = scores_base + int64_t(h - head_begin) * L;
    for (int64_t i = q_begin; i < q_end; ++i) {
      const float* q = qkv + i * row + off;
      const int64_t keys = causal ? i + 1 : L;
      float mx = -INFINITY;
      for (int64_t j = 0; j < keys; ++j) {
        const float* k = qkv + j * row + D + off;
        float s = 0;
#pragma omp simd reduction(+ : s)
        for (int64_t d = 0; d < Dh; ++d) s += q[d] * k[d];
        scores[j] = s * scale;
        mx = std::max(mx, scores[j]);
      }
      float total = 0;
      for (int64_t j = 0; j < keys; ++j) total += (scores[j] = std::exp(scores[j] - mx));
      const float inv = 1.0f / total;
      float* o = out + (i - q_begin) * D + off;
      std::fill(o, o + Dh, 0.0f);
      for (int64_t j = 0; j < keys; ++j) {
        const float* v = qkv + j * row + 2 * D + off;
        const float p = scores[j] * inv;
#pragma omp simd
        for (int64_t d = 0; d < Dh; ++d) o[d] += p * v[d];
      }
    }
  }
}

void depthwise_conv3x3(const float* x, int64_t C, int64_t S, int stride, const float* w, const float* b,
                       float* y) {
  // x (C,S,S), w (C,1,3,3), y (C,So,So)
  const int64_t So = (S - 1) / stride + 1;
  // Outputs whose 3×3 window lies inside the image (rows and columns 1 … last) take all nine taps without a
  // bounds test, which vectorizes along the row; the border outputs skip the taps in the padding. Either way
  // each output adds bias, tap (0,0), (0,1) … (2,2) in that order, so the two paths agree bit for bit.
  const int64_t last = S >= 2 ? std::min(So - 1, (S - 2) / stride) : -1;
  // Channels are independent; a single frame's layer is large enough to share out (≥ 64k taps).
#pragma omp parallel for schedule(static) if (C * So * So * 9 >= (int64_t(1) << 16) && !omp_in_parallel())
  for (int64_t c = 0; c < C; ++c) {
    const float* xc = x + c * S * S;
    const float* wc = w + c * 9;
    float* yc = y + c * So * So;
    const float bias = b ? b[c] : 0.0f;
    const auto border = [&](int64_t oy, int64_t ox) {
      float acc = bias;
      for (int ky = 0; ky < 3; ++ky) {
        const int64_t iy = oy * stride + ky - 1;
        if (iy < 0 || iy >= S) continue;
        for (int kx = 0; kx < 3; ++kx) {
          const int64_t ix = ox * stride + kx - 1;
          if (ix < 0 || ix >= S) continue;
          acc += wc[ky * 3 + kx] * xc[iy * S + ix];
        }
      }
      yc[oy * So + ox] = acc;
    };
    const float w0 = wc[0], w1 = wc[1], w2 = wc[2], w3 = wc[3], w4 = wc[4], w5 = wc[5], w6 = wc[6],
                w7 = wc[7], w8 = wc[8];
    for (int64_t oy = 0; oy < So; ++oy) {
      if (oy < 1 || oy > last) {
        for (int64_t ox = 0; ox < So; ++ox) border(oy, ox);
        continue;
      }
      // Rows oy·stride − 1 … + 1; output ox reads their columns ox·stride − 1 … + 1.
      const float* r0 = xc + (oy * stride - 1) * S;
      const float *r1 = r0 + S, *r2 = r1 + S;
      float* yr = yc + oy * So;
      border(oy, 0);
#pragma omp simd
      for (int64_t ox = 1; ox <= last; ++ox) {
        const int64_t i = ox * stride;
        float acc = bias;
        acc += w0 * r0[i - 1], acc += w1 * r0[i], acc += w2 * r0[i + 1];
        acc += w3 * r1[i - 1], acc += w4 * r1[i], acc += w5 * r1[i + 1];
        acc += w6 * r2[i - 1], acc += w7 * r2[i], acc += w8 * r2[i + 1];
        yr[ox] = acc;
      }
      for (int64_t ox = last + 1; ox < So; ++ox) border(oy, ox);
    }
  }
}

void pointwise_conv(const float* x, int64_t C_in, int64_t P, const float* w, const float* b, int64_t C_out,
                    float* y) {
  // y (C_out,P) = w (C_out,C_in) · x (C_in,P) + b
  if (b)
    for (int64_t o = 0; o < C_out; ++o) std::fill(y + o * P, y + (o + 1) * P, b[o]);
  gemm::sgemm(C_out, P, C_in, 1.0f, w, C_in, 1, x, P, 1, b ? 1.0f : 0.0f, y, P, 1);
}

void group_norm_gelu(const float* x, int64_t C, int64_t P, int groups, const float* w, const float* b,
                     float eps, float* y) {
  // x, y (C,P); group g holds channels [g·C/groups, (g+1)·C/groups)
  assert(groups > 0 && C % groups == 0);
  const int64_t Cg = C / groups, M = Cg * P;
  // Groups are independent (their statistics too).
#pragma omp parallel for schedule(static) if (C * P >= (int64_t(1) << 14) && !omp_in_parallel())
  for (int g = 0; g < groups; ++g) {
    const float* xg = x + int64_t(g) * M;
    float* yg = y + int64_t(g) * M;
    // Statistics in double, as the training op (summed in SIMD lanes, as layer_norm).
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
    const float mu = float(mu_d), r = float(1.0 / std::sqrt(v / double(M) + double(eps)));
    for (int64_t c = 0; c < Cg; ++c) {
      const int64_t ch = int64_t(g) * Cg + c;
      const float a = r * w[ch], sh = b[ch] - mu * r * w[ch];
      const float* xc = xg + c * P;
      float* yc = yg + c * P;
#pragma omp simd
      for (int64_t i = 0; i < P; ++i) yc[i] = xc[i] * a + sh;
      gelu_inplace(yc, P);
    }
  }
}

void adaptive_avg_pool(const float* x, int64_t C, int64_t S, int64_t p, float* y) {
  // x (C,S,S) -> y (C,p,p)
  for (int64_t c = 0; c < C; ++c)
    for (int64_t i = 0; i < p; ++i) {
      const int64_t y0 = i * S / p, y1 = ((i + 1) * S + p - 1) / p;
      for (int64_t j = 0; j < p; ++j) {
        const int64_t x0 = j * S / p, x1 = ((j + 1) * S + p - 1) / p;
        float s = 0;
        for (int64_t yy = y0; yy < y1; ++yy)
          for (int64_t xx = x0; xx < x1; ++xx) s += x[(c * S + yy) * S + xx];
        y[(c * p + i) * p + j] = s / float((y1 - y0) * (x1 - x0));
      }
    }
}

void mask_moments(const float* mask, int64_t S, float* y) {
  // mask (S,S) -> y (7); cell (i, j) sits at u = (j + ½)/S − ½, v = (i + ½)/S − ½.
  auto coord = [S](int64_t k) { return (double(k) + 0.5) / double(S) - 0.5; };
  double mass = 0, su = 0, sv = 0;
  for (int64_t i = 0; i < S; ++i)
    for (int64_t j = 0; j < S; ++j) {
      const double m = mask[i * S + j];
      mass += m, su += m * coord(j), sv += m * coord(i);
    }
  const double floored = mass + 1e-6;  // the training module's floor: an empty mask averages to 0
  const double mean_u = su / floored, mean_v = sv / floored;
  double r2 = 0, r4 = 0, re2 = 0, im2 = 0, re4 = 0, im4 = 0;
  for (int64_t i = 0; i < S; ++i)
    for (int64_t j = 0; j < S; ++j) {
      const double m = mask[i * S + j];
      const double du = coord(j) - mean_u, dv = coord(i) - mean_v;
      const double a = du * du - dv * dv, b = 2 * du * dv, r = du * du + dv * dv;  // (du + i dv)²
      r2 += m * r, r4 += m * r * r, re2 += m * a, im2 += m * b, re4 += m * (a * a - b * b),
          im4 += m * 2 * a * b;
    }
  const double norm2 = r2 / floored + 1e-9, norm4 = r4 / floored + 1e-12;
  y[0] = float(4 * mean_u);
  y[1] = float(4 * mean_v);
  y[2] = float(0.5 * std::log((mass + 0.5) / double(S * S)));
  y[3] = float(re2 / floored / norm2);
  y[4] = float(im2 / floored / norm2);
  y[5] = float(re4 / floored / norm4);
  y[6] = float(im4 / floored / norm4);
}

}  // namespace wm::nn::inference
