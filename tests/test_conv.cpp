// Convolution, adaptive average pooling and group norm (alone and fused with GELU): gradient checks of every
// path, float32 forward and backward against naive reference loops at the visual adapter's real shapes, fast
// path vs general path, non-contiguous inputs, thread-count determinism and error messages.
#include <gtest/gtest.h>
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <string>
#include <vector>

#include "core/autograd.h"
#include "core/ops/conv.h"
#include "core/ops/elementwise.h"
#include "core/ops/group_norm.h"
#include "core/ops/pool.h"
#include "gradcheck.h"

using namespace wm;
using wm::testing::gradcheck;
using wm::testing::leaf;

namespace {

// ------------------------------------------------------------------------------ naive references (double)

struct Geo {
  int64_t N, C_in, H, W, C_out, kH, kW;
  int sh, sw, ph, pw, groups;
  int64_t Ho() const { return (H + 2 * ph - kH) / sh + 1; }
  int64_t Wo() const { return (W + 2 * pw - kW) / sw + 1; }
};

Geo geo_of(const Tensor& x, const Tensor& w, int sh, int sw, int ph, int pw, int groups) {
  return Geo{x.size(0), x.size(1), x.size(2), x.size(3), w.size(0), w.size(2),
             w.size(3), sh,        sw,        ph,        pw,        groups};
}

// Calls f(n, co, oh, ow, ci, kh, kw, ih, iw) for every in-bounds term of the convolution sum.
template <class F>
void for_each_term(const Geo& g, F&& f) {
  const int64_t cig = g.C_in / g.groups, cog = g.C_out / g.groups;
  for (int64_t n = 0; n < g.N; ++n)
    for (int64_t co = 0; co < g.C_out; ++co)
      for (int64_t oh = 0; oh < g.Ho(); ++oh)
        for (int64_t ow = 0; ow < g.Wo(); ++ow)
          for (int64_t cl = 0; cl < cig; ++cl)
            for (int64_t kh = 0; kh < g.kH; ++kh)
              for (int64_t kw = 0; kw < g.kW; ++kw) {
                const int64_t ih = oh * g.sh - g.ph + kh, iw = ow * g.sw - g.pw + kw;
                if (ih < 0 || ih >= g.H || iw < 0 || iw >= g.W) continue;
                f(n, co, oh, ow, (co / cog) * cig + cl, cl, kh, kw, ih, iw);
              }
}

std::vector<double> ref_conv(const Geo& g, const std::vector<double>& x, const std::vector<double>& w,
                             const std::vector<double>& b) {
  const int64_t Ho = g.Ho(), Wo = g.Wo(), cig = g.C_in / g.groups;
  std::vector<double> y(g.N * g.C_out * Ho * Wo, 0.0);
  for (int64_t n = 0; n < g.N; ++n)
    for (int64_t co = 0; co < g.C_out; ++co)
      for (int64_t i = 0; i < Ho * Wo; ++i) y[(n * g.C_out + co) * Ho * Wo + i] = b.empty() ? 0.0 : b[co];
  for_each_term(g, [&](int64_t n, int64_t co, int64_t oh, int64_t ow, int64_t ci, int64_t cl, int64_t kh,
                       int64_t kw, int64_t ih, int64_t iw) {
    y[((n * g.C_out + co) * Ho + oh) * Wo + ow] +=
        w[((co * cig + cl) * g.kH + kh) * g.kW + kw] * x[((n * g.C_in + ci) * g.H + ih) * g.W + iw];
  });
  return y;
}

// dx, dw, db of the convolution sum for output gradient gy (all by definition).
void ref_conv_backward(const Geo& g, const std::vector<double>& x, const std::vector<double>& w,
                       const std::vector<double>& gy, std::vector<double>& dx, std::vector<double>& dw,
                       std::vector<double>& db) {
  const int64_t Ho = g.Ho(), Wo = g.Wo(), cig = g.C_in / g.groups;
  dx.assign(g.N * g.C_in * g.H * g.W, 0.0);
  dw.assign(g.C_out * cig * g.kH * g.kW, 0.0);
  db.assign(g.C_out, 0.0);
  for (int64_t n = 0; n < g.N; ++n)
    for (int64_t co = 0; co < g.C_out; ++co)
      for (int64_t i = 0; i < Ho * Wo; ++i) db[co] += gy[(n * g.C_out + co) * Ho * Wo + i];
  for_each_term(g, [&](int64_t n, int64_t co, int64_t oh, int64_t ow, int64_t ci, int64_t cl, int64_t kh,
                       int64_t kw, int64_t ih, int64_t iw) {
    const double gv = gy[((n * g.C_out + co) * Ho + oh) * Wo + ow];
    const int64_t wi = ((co * cig + cl) * g.kH + kh) * g.kW + kw,
                  xi = ((n * g.C_in + ci) * g.H + ih) * g.W + iw;
    dw[wi] += gv * x[xi];
    dx[xi] += gv * w[wi];
  });
}

// |a − r| <= tol·max|r| elementwise (float32 results against a double reference).
::testing::AssertionResult close_to(const std::vector<double>& a, const std::vector<double>& r, double tol,
                                    const char* what) {
  if (a.size() != r.size())
    return ::testing::AssertionFailure() << what << ": size " << a.size() << " vs " << r.size();
  double scale = 0;
  for (double v : r) scale = std::max(scale, std::abs(v));
  for (size_t i = 0; i < a.size(); ++i)
    if (!(std::abs(a[i] - r[i]) <= tol * scale + 1e-12))
      return ::testing::AssertionFailure()
             << what << "[" << i << "]: " << a[i] << " vs reference " << r[i] << " (scale " << scale << ")";
  return ::testing::AssertionSuccess();
}

Tensor randf(const Shape& s, uint64_t seed, double stddev = 1.0) {
  Rng rng(seed);
  return Tensor::randn(s, rng, DType::F32, stddev);
}

std::vector<double> vec(const Tensor& t) { return t.to_vector(); }

// Checks forward and (dx, dw, db) of a float32 conv2d against the double references.
void check_conv_against_reference(const Shape& xs, const Shape& ws, int stride, int pad, int groups,
                                  uint64_t seed, bool x_grad = true) {
  SCOPED_TRACE("x " + xs.str() + " w " + ws.str() + " stride " + std::to_string(stride) + " groups " +
               std::to_string(groups));
  Tensor x = randf(xs, seed), w = randf(ws, seed + 1, 0.3), b = randf({ws[0]}, seed + 2);
  if (x_grad) x.set_requires_grad(true);
  w.set_requires_grad(true), b.set_requires_grad(true);
  Tensor y = conv2d(x, w, b, stride, pad, groups);
  const Geo g = geo_of(x, w, stride, stride, pad, pad, groups);
  ASSERT_EQ(y.shape(), (Shape{g.N, g.C_out, g.Ho(), g.Wo()}));
  EXPECT_TRUE(close_to(vec(y), ref_conv(g, vec(x), vec(w), vec(b)), 1e-5, "y"));
  Tensor gy = randf(y.shape(), seed + 3);
  y.backward(gy);
  std::vector<double> dx, dw, db;
  ref_conv_backward(g, vec(x), vec(w), vec(gy), dx, dw, db);
  if (x_grad) {
    EXPECT_TRUE(close_to(vec(x.grad()), dx, 1e-5, "dx"));
  } else {
    EXPECT_FALSE(x.grad().defined());
  }
  EXPECT_TRUE(close_to(vec(w.grad()), dw, 1e-5, "dw"));
  EXPECT_TRUE(close_to(vec(b.grad()), db, 1e-5, "db"));
}

template <class F>
void expect_message(F&& f, const std::vector<std::string>& parts) {
  try {
    f();
    ADD_FAILURE() << "expected std::invalid_argument";
  } catch (const std::invalid_argument& e) {
    const std::string m = e.what();
    for (const std::string& p : parts)
      EXPECT_NE(m.find(p), std::string::npos) << "'" << p << "' not in: " << m;
  }
}

}  // namespace

// ----------------------------------------------------------------------------------------- gradient checks

TEST(Conv2d, GeneralPathGradients) {
  // Stride 2, padding 1, groups 2, a non-square kernel.
  Tensor x = leaf({2, 4, 5, 6}, 1), w = leaf({6, 2, 3, 2}, 2), b = leaf({6}, 3);
  EXPECT_TRUE(gradcheck([&] { return conv2d(x, w, b, 2, 1, 2); }, {x, w, b}));
  // Separate strides and paddings; no bias.
  Tensor w1 = leaf({3, 4, 2, 3}, 4);
  EXPECT_TRUE(gradcheck([&] { return conv2d(x, w1, Tensor(), 2, 1, 0, 2, 1); }, {x, w1}));
  // A 3x3 depthwise conv that misses the fast path (padding 0) and a grouped 1x1 conv.
  Tensor wd = leaf({4, 1, 3, 3}, 5), bd = leaf({4}, 6), wg = leaf({6, 2, 1, 1}, 7);
  EXPECT_TRUE(gradcheck([&] { return conv2d(x, wd, bd, 1, 0, 4); }, {x, wd, bd}));
  EXPECT_TRUE(gradcheck([&] { return conv2d(x, wg, b, 1, 0, 2); }, {x, wg, b}));
}

TEST(Conv2d, DepthwiseFastPathGradients) {
  for (int stride : {1, 2}) {
    SCOPED_TRACE(stride);
    // Odd and even extents, so both deinterleave parities and every border case of stride 2 show up.
    Tensor x = leaf({2, 3, 5, 6}, 10 + stride), w = leaf({3, 1, 3, 3}, 20 + stride),
           b = leaf({3}, 30 + stride);
    EXPECT_TRUE(gradcheck([&] { return conv2d(x, w, b, stride, 1, 3); }, {x, w, b}));
    Tensor x2 = leaf({1, 2, 6, 5}, 40 + stride), w2 = leaf({2, 1, 3, 3}, 50 + stride);
    EXPECT_TRUE(gradcheck([&] { return conv2d(x2, w2, Tensor(), stride, 1, 2); }, {x2, w2}));
  }
  // 1x1 and 2x2 planes: every tap but the centre reads padding.
  Tensor x = leaf({2, 2, 1, 2}, 60), w = leaf({2, 1, 3, 3}, 61), b = leaf({2}, 62);
  EXPECT_TRUE(gradcheck([&] { return conv2d(x, w, b, 2, 1, 2); }, {x, w, b}));
  EXPECT_TRUE(gradcheck([&] { return conv2d(x, w, b, 1, 1, 2); }, {x, w, b}));
}

TEST(Conv2d, PointwiseFastPathGradients) {
  Tensor x = leaf({2, 3, 4, 5}, 70), w = leaf({4, 3, 1, 1}, 71), b = leaf({4}, 72);
  EXPECT_TRUE(gradcheck([&] { return conv2d(x, w, b); }, {x, w, b}));
  EXPECT_TRUE(gradcheck([&] { return conv2d(x, w, Tensor()); }, {x, w}));
  // Only the weight (the adapter's first layer sees data that needs no gradient).
  Tensor xd = x.detach();
  EXPECT_TRUE(gradcheck([&] { return conv2d(xd, w, b); }, {w, b}));
}

TEST(Conv2d, GradientThroughNonContiguousInput) {
  // The leaf is NHWC; the op sees its NCHW permutation, and its gradient must land back in NHWC order.
  Tensor xl = leaf({2, 4, 5, 3}, 80);
  Tensor wd = leaf({3, 1, 3, 3}, 81), wp = leaf({2, 3, 1, 1}, 82), wg = leaf({2, 3, 3, 2}, 83);
  EXPECT_TRUE(gradcheck([&] { return conv2d(xl.permute({0, 3, 1, 2}), wd, Tensor(), 2, 1, 3); }, {xl, wd}));
  EXPECT_TRUE(gradcheck([&] { return conv2d(xl.permute({0, 3, 1, 2}), wp, Tensor()); }, {xl, wp}));
  EXPECT_TRUE(gradcheck([&] { return conv2d(xl.permute({0, 3, 1, 2}), wg, Tensor(), 1, 1); }, {xl, wg}));
}

TEST(AdaptiveAvgPool2d, Gradients) {
  Tensor x = leaf({2, 3, 4, 6}, 90);
  EXPECT_TRUE(gradcheck([&] { return adaptive_avg_pool2d(x, 2, 3); }, {x}));  // divisible
  Tensor x2 = leaf({2, 2, 5, 7}, 91);
  EXPECT_TRUE(gradcheck([&] { return adaptive_avg_pool2d(x2, 3, 4); }, {x2}));  // overlapping bins
  EXPECT_TRUE(gradcheck([&] { return adaptive_avg_pool2d(x2, 5, 7); }, {x2}));  // identity
  Tensor x3 = leaf({3, 4, 4}, 92);
  EXPECT_TRUE(gradcheck([&] { return adaptive_avg_pool2d(x3, 3, 1); }, {x3}));  // (C,H,W), mixed
}

TEST(AdaptiveAvgPool2d, MatchesBinDefinition) {
  Tensor x = randf({2, 3, 32, 32}, 93);
  for (auto [oh, ow] : {std::pair{8, 8}, std::pair{5, 3}, std::pair{32, 7}}) {
    std::vector<double> y = vec(adaptive_avg_pool2d(x, oh, ow)), xv = vec(x), r;
    for (int64_t p = 0; p < 6; ++p)
      for (int64_t i = 0; i < oh; ++i)
        for (int64_t j = 0; j < ow; ++j) {
          const int64_t h0 = i * 32 / oh, h1 = ((i + 1) * 32 + oh - 1) / oh;
          const int64_t w0 = j * 32 / ow, w1 = ((j + 1) * 32 + ow - 1) / ow;
          double s = 0;
          for (int64_t h = h0; h < h1; ++h)
            for (int64_t w = w0; w < w1; ++w) s += xv[(p * 32 + h) * 32 + w];
          r.push_back(s / double((h1 - h0) * (w1 - w0)));
        }
    EXPECT_TRUE(close_to(y, r, 1e-6, "pool"));
  }
}

TEST(GroupNorm, Gradients) {
  Tensor x = leaf({2, 6, 3, 2}, 100), w = leaf({6}, 101), b = leaf({6}, 102);
  EXPECT_TRUE(gradcheck([&] { return group_norm(x, 3, w, b); }, {x, w, b}));
  EXPECT_TRUE(gradcheck([&] { return group_norm(x, 3, Tensor(), Tensor()); }, {x}));
  EXPECT_TRUE(gradcheck([&] { return group_norm(x, 1, w, Tensor(), 1e-3); }, {x, w}));
  Tensor x3 = leaf({3, 4, 5}, 103), b3 = leaf({4}, 104);
  EXPECT_TRUE(gradcheck([&] { return group_norm(x3, 4, Tensor(), b3); }, {x3, b3}));  // one channel a group
  // Non-contiguous input.
  Tensor xl = leaf({2, 3, 6}, 105);
  EXPECT_TRUE(gradcheck([&] { return group_norm(xl.transpose(1, 2), 2, w, b); }, {xl, w, b}));
}

TEST(GroupNorm, MatchesDefinitionAtAdapterShape) {
  // Values with a large common offset: a one-pass E[x²] − E[x]² variance would lose most digits in float.
  const int64_t N = 4, C = 64, S = 32 * 32, G = 8, M = C / G * S;
  std::vector<double> xv = vec(randf({N, C, 32, 32}, 110, 2.0));
  for (double& v : xv) v += 50.0;
  Tensor x = Tensor::from_vector(xv, {N, C, 32, 32}), w = randf({C}, 111), b = randf({C}, 112);
  x.set_requires_grad(true), w.set_requires_grad(true), b.set_requires_grad(true);
  xv = vec(x);  // as rounded to float
  Tensor y = group_norm(x, G, w, b);
  Tensor gy = randf(y.shape(), 113);
  y.backward(gy);
  std::vector<double> wv = vec(w), bv = vec(b), gv = vec(gy), ry(xv.size()), rdx(xv.size());
  std::vector<double> rdw(C, 0.0), rdb(C, 0.0);
  for (int64_t t = 0; t < N * G; ++t) {
    const int64_t base = t * M, c0 = (t % G) * (C / G);
    double mu = 0, var = 0;
    for (int64_t i = 0; i < M; ++i) mu += xv[base + i];
    mu /= M;
    for (int64_t i = 0; i < M; ++i) var += (xv[base + i] - mu) * (xv[base + i] - mu);
    const double r = 1 / std::sqrt(var / M + 1e-5);
    double m1 = 0, m2 = 0;
    for (int64_t i = 0; i < M; ++i) {
      const int64_t c = c0 + i / S;
      const double xh = (xv[base + i] - mu) * r, g = gv[base + i];
      ry[base + i] = xh * wv[c] + bv[c];
      rdw[c] += g * xh, rdb[c] += g;
      m1 += g * wv[c], m2 += g * wv[c] * xh;
    }
    m1 /= M, m2 /= M;
    for (int64_t i = 0; i < M; ++i) {
      const int64_t c = c0 + i / S;
      const double xh = (xv[base + i] - mu) * r;
      rdx[base + i] = r * (gv[base + i] * wv[c] - m1 - xh * m2);
    }
  }
  EXPECT_TRUE(close_to(vec(y), ry, 2e-5, "y"));
  EXPECT_TRUE(close_to(vec(x.grad()), rdx, 2e-5, "dx"));
  EXPECT_TRUE(close_to(vec(w.grad()), rdw, 2e-5, "dweight"));
  EXPECT_TRUE(close_to(vec(b.grad()), rdb, 2e-5, "dbias"));
}

TEST(GroupNormGelu, Gradients) {
  Tensor x = leaf({2, 6, 3, 2}, 120), w = leaf({6}, 121), b = leaf({6}, 122);
  EXPECT_TRUE(gradcheck([&] { return group_norm_gelu(x, 3, w, b); }, {x, w, b}));
  EXPECT_TRUE(gradcheck([&] { return group_norm_gelu(x, 3, Tensor(), Tensor()); }, {x}));
  EXPECT_TRUE(gradcheck([&] { return group_norm_gelu(x, 1, Tensor(), b, 1e-3); }, {x, b}));
  Tensor xl = leaf({2, 3, 6}, 123);
  EXPECT_TRUE(gradcheck([&] { return group_norm_gelu(xl.transpose(1, 2), 2, w, b); }, {xl, w, b}));
  // Inside a chain, so that the intermediate gradients start without a buffer (the backward writes
  // instead of adding): dw conv -> pw conv -> GN+GELU -> strided dw conv.
  Tensor xc = leaf({2, 3, 6, 6}, 124), wd = leaf({3, 1, 3, 3}, 125), wp = leaf({4, 3, 1, 1}, 126);
  Tensor wd2 = leaf({4, 1, 3, 3}, 127), g4 = leaf({4}, 128), b4 = leaf({4}, 129);
  EXPECT_TRUE(gradcheck(
      [&] {
        Tensor h = conv2d(conv2d(xc, wd, Tensor(), 1, 1, 3), wp, Tensor());
        return conv2d(group_norm_gelu(h, 2, g4, b4), wd2, Tensor(), 2, 1, 4);
      },
      {xc, wd, wp, wd2, g4, b4}));
}

TEST(GroupNormGelu, MatchesUnfusedAtAdapterShape) {
  // The fused op against group_norm followed by gelu, float32, the adapter's first stage at N = 64: large
  // enough (16 MiB) for the streaming stores of both ops' outputs and of the fused input gradient.
  const int64_t N = 64, C = 64, G = 8;
  auto run = [&](bool fused, std::vector<std::vector<double>>& out) {
    Tensor x = randf({N, C, 32, 32}, 130, 2.0), w = randf({C}, 131), b = randf({C}, 132);
    x.set_requires_grad(true), w.set_requires_grad(true), b.set_requires_grad(true);
    Tensor y = fused ? group_norm_gelu(x, G, w, b) : gelu(group_norm(x, G, w, b));
    y.backward(randf(y.shape(), 133));
    out = {vec(y), vec(x.grad()), vec(w.grad()), vec(b.grad())};
  };
  std::vector<std::vector<double>> f, u;
  run(true, f);
  run(false, u);
  EXPECT_EQ(f[0], u[0]);  // the same float expressions in the same order
  EXPECT_TRUE(close_to(f[1], u[1], 1e-5, "dx"));
  EXPECT_TRUE(close_to(f[2], u[2], 1e-5, "dweight"));
  EXPECT_TRUE(close_to(f[3], u[3], 1e-5, "dbias"));
}

// --------------------------------------------------------------- float32 at the adapter's real shapes

TEST(Conv2d, AdapterLayersMatchReference) {
  // The visual adapter's convolutions at N = 4: dw3x3(33) -> pw 33->64 -> dw3x3/2(64) -> pw 64->128 ->
  // dw3x3/2(128) -> pw 128->128. The first layer sees data (no input gradient).
  check_conv_against_reference({4, 33, 32, 32}, {33, 1, 3, 3}, 1, 1, 33, 200, /*x_grad=*/false);
  check_conv_against_reference({4, 33, 32, 32}, {64, 33, 1, 1}, 1, 0, 1, 210);
  check_conv_against_reference({4, 64, 32, 32}, {64, 1, 3, 3}, 2, 1, 64, 220);
  check_conv_against_reference({4, 64, 16, 16}, {128, 64, 1, 1}, 1, 0, 1, 230);
  check_conv_against_reference({4, 128, 16, 16}, {128, 1, 3, 3}, 2, 1, 128, 240);
  check_conv_against_reference({4, 128, 8, 8}, {128, 128, 1, 1}, 1, 0, 1, 250);
}

TEST(Conv2d, GeneralPathMatchesReference) {
  check_conv_against_reference({3, 6, 9, 11}, {4, 3, 3, 3}, 2, 1, 2, 260);
  check_conv_against_reference({2, 5, 8, 8}, {7, 5, 5, 5}, 1, 2, 1, 270);
  // More samples than weight-gradient chunks: partial sums over uneven chunks of the batch.
  check_conv_against_reference({45, 3, 6, 6}, {3, 1, 3, 3}, 2, 1, 3, 280);
  check_conv_against_reference({45, 3, 6, 6}, {4, 3, 1, 1}, 1, 0, 1, 290);
  check_conv_against_reference({45, 3, 6, 6}, {4, 3, 3, 3}, 1, 1, 1, 300);
}

TEST(Conv2d, FastPathsMatchGeneralPath) {
  // Depthwise 3x3 equals a dense conv whose weight is block diagonal (the general im2col path); a 1x1
  // conv equals a 3x3 conv with padding 1 whose only non-zero tap is the centre.
  const int64_t N = 4, C = 33;
  for (int stride : {1, 2}) {
    SCOPED_TRACE(stride);
    Tensor x = randf({N, C, 32, 32}, 300 + stride), wd = randf({C, 1, 3, 3}, 310 + stride),
           b = randf({C}, 320);
    std::vector<double> dense(C * C * 9, 0.0), wdv = vec(wd);
    for (int64_t c = 0; c < C; ++c)
      for (int k = 0; k < 9; ++k) dense[(c * C + c) * 9 + k] = wdv[c * 9 + k];
    Tensor wf = Tensor::from_vector(dense, {C, C, 3, 3});
    x.set_requires_grad(true), wd.set_requires_grad(true), wf.set_requires_grad(true);
    Tensor yd = conv2d(x, wd, b, stride, 1, C);
    Tensor gy = randf(yd.shape(), 330);
    yd.backward(gy);
    std::vector<double> dx_fast = vec(x.grad()), dw_fast = vec(wd.grad());
    x.clear_grad();
    Tensor yf = conv2d(x, wf, b, stride, 1, 1);
    yf.backward(gy);
    EXPECT_TRUE(close_to(vec(yd), vec(yf), 1e-6, "y"));
    EXPECT_TRUE(close_to(dx_fast, vec(x.grad()), 1e-6, "dx"));
    std::vector<double> dwf = vec(wf.grad()), diag;
    for (int64_t c = 0; c < C; ++c)
      for (int k = 0; k < 9; ++k) diag.push_back(dwf[(c * C + c) * 9 + k]);
    EXPECT_TRUE(close_to(dw_fast, diag, 1e-5, "dw"));
  }
  Tensor x = randf({N, C, 32, 32}, 340), wp = randf({64, C, 1, 1}, 341), b = randf({64}, 342);
  std::vector<double> centre(64 * C * 9, 0.0), wpv = vec(wp);
  for (int64_t i = 0; i < 64 * C; ++i) centre[i * 9 + 4] = wpv[i];
  Tensor w3 = Tensor::from_vector(centre, {64, C, 3, 3});
  EXPECT_TRUE(close_to(vec(conv2d(x, wp, b)), vec(conv2d(x, w3, b, 1, 1)), 1e-6, "pointwise"));
}

TEST(Conv2d, NonContiguousInputMatchesContiguousCopy) {
  // An NHWC buffer permuted to NCHW, and a sliced (every other column) view.
  Tensor nhwc = randf({3, 12, 12, 8}, 400);
  Tensor xv = nhwc.permute({0, 3, 1, 2});
  ASSERT_FALSE(xv.is_contiguous());
  Tensor xc = xv.contiguous();
  Tensor wd = randf({8, 1, 3, 3}, 401), wp = randf({5, 8, 1, 1}, 402), wg = randf({4, 4, 3, 3}, 403);
  Tensor b8 = randf({8}, 404);
  auto same = [](const Tensor& a, const Tensor& b) { EXPECT_EQ(a.to_vector(), b.to_vector()); };
  same(conv2d(xv, wd, b8, 1, 1, 8), conv2d(xc, wd, b8, 1, 1, 8));
  same(conv2d(xv, wd, b8, 2, 1, 8), conv2d(xc, wd, b8, 2, 1, 8));
  same(conv2d(xv, wp, Tensor()), conv2d(xc, wp, Tensor()));
  same(conv2d(xv, wg, Tensor(), 2, 1, 2), conv2d(xc, wg, Tensor(), 2, 1, 2));
  Tensor xs = xv.slice(3, 0, 12, 2);
  same(conv2d(xs, wd, b8, 1, 1, 8), conv2d(xs.contiguous(), wd, b8, 1, 1, 8));
  same(adaptive_avg_pool2d(xv, 4, 4), adaptive_avg_pool2d(xc, 4, 4));
  same(adaptive_avg_pool2d(xs, 5, 3), adaptive_avg_pool2d(xs.contiguous(), 5, 3));
  same(group_norm(xv, 4, b8, b8), group_norm(xc, 4, b8, b8));
  // A non-contiguous weight too.
  Tensor wt = randf({8, 5, 1, 1}, 405).transpose(0, 1);
  same(conv2d(xc, wt, Tensor()), conv2d(xc, wt.contiguous(), Tensor()));
}

TEST(Conv2d, LargeDepthwiseMatchesPerSample) {
  // At 16 MiB and more the depthwise output and input gradient are written with streaming stores; each
  // plane must still equal the small (cached) computation of its own sample.
  const int64_t N = 64, C = 64;
  for (int stride : {1, 2}) {
    Tensor x = randf({N, C, 32, 32}, 500 + stride), w = randf({C, 1, 3, 3}, 510 + stride);
    Tensor b = randf({C}, 520 + stride);
    x.set_requires_grad(true);
    Tensor y = conv2d(x, w, b, stride, 1, C);
    Tensor gy = randf(y.shape(), 530 + stride);
    y.backward(gy);
    const std::vector<double> yv = vec(y), dxv = vec(x.grad());
    const int64_t ys = yv.size() / N, xs = dxv.size() / N;
    for (int64_t n : {int64_t(0), N / 2, N - 1}) {
      Tensor xn = x.detach().narrow(0, n, 1).contiguous();
      xn.set_requires_grad(true);
      Tensor yn = conv2d(xn, w, b, stride, 1, C);
      yn.backward(gy.narrow(0, n, 1).contiguous());
      EXPECT_EQ(vec(yn), std::vector<double>(yv.begin() + n * ys, yv.begin() + (n + 1) * ys)) << stride;
      EXPECT_EQ(vec(xn.grad()), std::vector<double>(dxv.begin() + n * xs, dxv.begin() + (n + 1) * xs))
          << stride;
    }
  }
}

TEST(Conv2d, ResultsDoNotDependOnThreadCount) {
  const int saved = omp_get_max_threads();
  auto run = [](int threads) {
    omp_set_num_threads(threads);
    std::vector<std::vector<double>> out;
    struct Case {
      Shape xs, ws;
      int stride, pad, groups;
    };
    for (const Case& c :
         {Case{{40, 16, 16, 16}, {16, 1, 3, 3}, 2, 1, 16}, Case{{40, 16, 8, 8}, {32, 16, 1, 1}, 1, 0, 1},
          Case{{40, 8, 8, 8}, {8, 4, 3, 3}, 1, 1, 2}}) {
      Tensor x = randf(c.xs, 500), w = randf(c.ws, 501), b = randf({c.ws[0]}, 502);
      x.set_requires_grad(true), w.set_requires_grad(true), b.set_requires_grad(true);
      Tensor y = conv2d(x, w, b, c.stride, c.pad, c.groups);
      y.backward(randf(y.shape(), 503));
      out.insert(out.end(), {vec(y), vec(x.grad()), vec(w.grad()), vec(b.grad())});
    }
    Tensor x = randf({40, 32, 8, 8}, 504), gw = randf({32}, 505), gb = randf({32}, 506);
    x.set_requires_grad(true), gw.set_requires_grad(true), gb.set_requires_grad(true);
    Tensor y = group_norm(x, 8, gw, gb);
    y.backward(randf(y.shape(), 507));
    out.insert(out.end(), {vec(y), vec(x.grad()), vec(gw.grad()), vec(gb.grad())});
    return out;
  };
  const auto one = run(1), two = run(2);
  omp_set_num_threads(saved);
  ASSERT_EQ(one.size(), two.size());
  for (size_t i = 0; i < one.size(); ++i) EXPECT_EQ(one[i], two[i]) << "output " << i;
}

// ------------------------------------------------------------------------------------------------ errors

TEST(Conv2d, ErrorsNameOpAndShapes) {
  Tensor x = Tensor::zeros({2, 3, 8, 8});
  expect_message(
      [&] {
        conv2d(x, Tensor::zeros({4, 2, 3, 3}), Tensor());
      },
      {"conv2d", "(2,3,8,8)", "(4,2,3,3)", "groups 1"});
  expect_message(
      [&] {
        conv2d(Tensor::zeros({2, 4, 8, 8}), Tensor::zeros({3, 2, 3, 3}), Tensor(), 1, 0, 2);
      },
      {"conv2d", "(3,2,3,3)", "groups 2"});
  expect_message(
      [&] {
        conv2d(x, Tensor::zeros({4, 3, 3, 3}), Tensor::zeros({5}));
      },
      {"conv2d", "(5,)", "(4,3,3,3)"});
  expect_message(
      [&] {
        conv2d(x, Tensor::zeros({4, 3, 9, 3}), Tensor());
      },
      {"conv2d", "(2,3,8,8)", "(4,3,9,3)"});
  expect_message(
      [&] {
        conv2d(Tensor::zeros({3, 8, 8}), Tensor::zeros({4, 3, 3, 3}), Tensor());
      },
      {"conv2d", "(3,8,8)"});
  expect_message([&] { conv2d(x, Tensor::zeros({4, 3, 3, 3}), Tensor(), 0, 0, 1); }, {"conv2d", "stride"});
  EXPECT_THROW(conv2d(x, Tensor::zeros({4, 3, 3, 3}, DType::F64), Tensor()), std::invalid_argument);
  expect_message(
      [&] {
        group_norm(Tensor::zeros({2, 6, 4}), 4, Tensor(), Tensor());
      },
      {"group_norm", "(2,6,4)", "groups 4"});
  expect_message(
      [&] {
        group_norm(Tensor::zeros({2, 6, 4}), 3, Tensor::zeros({5}), Tensor());
      },
      {"group_norm", "(5,)", "(2,6,4)"});
  expect_message([&] { adaptive_avg_pool2d(Tensor::zeros({8, 8}), 2, 2); }, {"adaptive_avg_pool2d", "(8,8)"});
  expect_message([&] { adaptive_avg_pool2d(x, 0, 2); }, {"adaptive_avg_pool2d", "(2,3,8,8)"});
}
