// Layer norm, softmax and scaled dot-product attention: gradient checks, forward values against direct
// reference formulas, layouts and error messages.
#include <gtest/gtest.h>

#include <cmath>
#include <limits>
#include <vector>

#include "core/ops/attention.h"
#include "core/ops/elementwise.h"
#include "core/ops/layer_norm.h"
#include "core/ops/loss.h"
#include "core/ops/softmax.h"
#include "core/parallel.h"
#include "gradcheck.h"

using namespace wm;
using wm::testing::gradcheck;
using wm::testing::leaf;

namespace {

// Reduces any output to a scalar with fixed random weights, so one gradcheck covers every output entry
// without one backward per element (used for the larger attention cases). masked_mean with an all-ones
// mask is a plain differentiable mean.
Tensor weighted_sum(const Tensor& y, uint64_t seed) {
  Rng rng(seed);
  Tensor w = Tensor::randn(y.shape(), rng, y.dtype());
  return masked_mean(mul(y, w), Tensor::ones(y.shape(), y.dtype()));
}

template <class Fn>
void expect_throw_containing(Fn&& fn, const std::vector<std::string>& parts) {
  try {
    fn();
    FAIL() << "expected std::invalid_argument";
  } catch (const std::invalid_argument& e) {
    std::string m = e.what();
    for (const auto& p : parts) EXPECT_NE(m.find(p), std::string::npos) << "'" << p << "' not in: " << m;
  }
}

}  // namespace

// ------------------------------------------------------------------------------------------- layer norm

TEST(LayerNorm, Gradients) {
  Tensor x = leaf({2, 3, 5}, 1), w = leaf({5}, 2), b = leaf({5}, 3);
  EXPECT_TRUE(gradcheck([&] { return layer_norm(x, w, b); }, {x, w, b}));
  EXPECT_TRUE(gradcheck([&] { return layer_norm(x, Tensor(), Tensor()); }, {x}));
  EXPECT_TRUE(gradcheck([&] { return layer_norm(x, w, Tensor()); }, {x, w}));
  EXPECT_TRUE(gradcheck([&] { return layer_norm(x, Tensor(), b, 0.1); }, {x, b}));
  // Non-contiguous input (a transposed view) and gradients only to the affine parameters.
  Tensor xt = leaf({5, 3}, 4);
  EXPECT_TRUE(gradcheck([&] { return layer_norm(xt.transpose(0, 1), w, b); }, {xt, w, b}));
  Tensor xc = x.detach();
  EXPECT_TRUE(gradcheck([&] { return layer_norm(xc, w, b); }, {w, b}));
}

TEST(LayerNorm, MatchesTwoPassReference) {
  for (DType dt : {DType::F64, DType::F32}) {
    Rng rng(7);
    const int64_t N = 37, C = 70;
    Tensor x = Tensor::randn({N, C}, rng, dt, 3.0), w = Tensor::randn({C}, rng, dt),
           b = Tensor::randn({C}, rng, dt);
    {
      NoGradGuard ng;
      x = add(x, 5.0);  // an offset mean stresses the variance computation
    }
    std::vector<double> xv = x.to_vector(), wv = w.to_vector(), bv = b.to_vector();
    std::vector<double> y = layer_norm(x, w, b, 1e-5).to_vector();
    double worst = 0;
    for (int64_t r = 0; r < N; ++r) {
      double mean = 0, var = 0;
      for (int64_t c = 0; c < C; ++c) mean += xv[r * C + c];
      mean /= C;
      for (int64_t c = 0; c < C; ++c) var += (xv[r * C + c] - mean) * (xv[r * C + c] - mean);
      var /= C;
      for (int64_t c = 0; c < C; ++c) {
        double ref = (xv[r * C + c] - mean) / std::sqrt(var + 1e-5) * wv[c] + bv[c];
        worst = std::max(worst, std::abs(ref - y[r * C + c]));
      }
    }
    EXPECT_LT(worst, dt == DType::F64 ? 1e-12 : 2e-5) << dtype_name(dt);
  }
}

TEST(LayerNorm, Float32BackwardMatchesFloat64AndIsDeterministic) {
  // Many rows so the weight/bias reduction uses several chunks.
  Rng rng(8);
  const int64_t N = 700, C = 48;
  Tensor x64 = Tensor::randn({N, C}, rng, DType::F64), w64 = Tensor::randn({C}, rng, DType::F64);
  Tensor b64 = Tensor::randn({C}, rng, DType::F64), g64 = Tensor::randn({N, C}, rng, DType::F64);
  auto run = [&](DType dt) {
    Tensor x = x64.to(dt).clone().detach(), w = w64.to(dt).clone().detach(), b = b64.to(dt).clone().detach();
    x.set_requires_grad(), w.set_requires_grad(), b.set_requires_grad();
    layer_norm(x, w, b).backward(g64.to(dt));
    return std::vector<std::vector<double>>{x.grad().to_vector(), w.grad().to_vector(), b.grad().to_vector()};
  };
  auto ref = run(DType::F64), f1 = run(DType::F32);
  const int saved = omp_get_max_threads();
  omp_set_num_threads(3);
  auto f2 = run(DType::F32);
  omp_set_num_threads(1);
  auto f3 = run(DType::F32);
  omp_set_num_threads(saved);
  for (int k = 0; k < 3; ++k) {
    EXPECT_EQ(f1[k], f2[k]) << "gradient " << k << " depends on the thread count";
    EXPECT_EQ(f1[k], f3[k]) << "gradient " << k << " depends on the thread count";
    double worst = 0, scale = 0;
    for (size_t i = 0; i < ref[k].size(); ++i) {
      worst = std::max(worst, std::abs(ref[k][i] - f1[k][i]));
      scale = std::max(scale, std::abs(ref[k][i]));
    }
    EXPECT_LT(worst, 1e-4 * std::max(1.0, scale)) << "gradient " << k;
  }
}

TEST(LayerNorm, ErrorsNameOpAndShapes) {
  Tensor x = Tensor::zeros({2, 4}), w = Tensor::zeros({3});
  expect_throw_containing([&] { layer_norm(x, w, Tensor()); }, {"layer_norm", "(3,)", "(2,4)"});
  expect_throw_containing([&] { layer_norm(x, Tensor(), Tensor::zeros({4}, DType::F64)); },
                          {"layer_norm", "bias"});
}

// ------------------------------------------------------------------------------------------- softmax

TEST(Softmax, Gradients) {
  Tensor x = leaf({3, 4}, 11);
  for (int dim : {0, -1, 1}) {
    EXPECT_TRUE(gradcheck([&] { return softmax(x, dim); }, {x})) << "softmax dim " << dim;
    EXPECT_TRUE(gradcheck([&] { return log_softmax(x, dim); }, {x})) << "log_softmax dim " << dim;
  }
  Tensor x3 = leaf({2, 3, 4}, 12);
  EXPECT_TRUE(gradcheck([&] { return softmax(x3, 1); }, {x3}));
  EXPECT_TRUE(gradcheck([&] { return log_softmax(x3.transpose(0, 2), 0); }, {x3}));
}

TEST(Softmax, MatchesReferenceAndIsStable) {
  // Inner extent above the 64-lane block width and a large offset that would overflow a naive exp.
  for (DType dt : {DType::F64, DType::F32}) {
    Rng rng(13);
    const int64_t A = 3, D = 5, I = 70;
    Tensor x = Tensor::randn({A, D, I}, rng, dt, 4.0);
    {
      NoGradGuard ng;
      x = add(x, 500.0);
    }
    std::vector<double> xv = x.to_vector();
    std::vector<double> s1 = softmax(x, 1).to_vector(), l1 = log_softmax(x, 1).to_vector();
    std::vector<double> s2 = softmax(x, -1).to_vector();
    double tol = dt == DType::F64 ? 1e-12 : 2e-5;
    for (int64_t a = 0; a < A; ++a)
      for (int64_t i = 0; i < I; ++i) {
        double m = -1e300, s = 0;
        for (int64_t d = 0; d < D; ++d) m = std::max(m, xv[(a * D + d) * I + i]);
        for (int64_t d = 0; d < D; ++d) s += std::exp(xv[(a * D + d) * I + i] - m);
        for (int64_t d = 0; d < D; ++d) {
          int64_t idx = (a * D + d) * I + i;
          EXPECT_NEAR(s1[idx], std::exp(xv[idx] - m) / s, tol);
          EXPECT_NEAR(l1[idx], xv[idx] - m - std::log(s), dt == DType::F64 ? 1e-10 : 1e-3);
        }
      }
    for (int64_t r = 0; r < A * D; ++r) {
      double sum = 0;
      for (int64_t i = 0; i < I; ++i) sum += s2[r * I + i];
      EXPECT_NEAR(sum, 1.0, tol * 10);
    }
  }
}

TEST(Softmax, MaskedLogitsGiveExactZeros) {
  const double ninf = -std::numeric_limits<double>::infinity();
  for (DType dt : {DType::F32, DType::F64}) {
    Tensor x = Tensor::from_vector({1.0, ninf, 2.0, ninf, 0.5, -1.0}, {2, 3}, dt);
    std::vector<double> y = softmax(x, 1).to_vector();
    EXPECT_EQ(y[1], 0.0);
    EXPECT_EQ(y[3], 0.0);
    EXPECT_NEAR(y[0] + y[2], 1.0, 1e-6);
    std::vector<double> yc = softmax(x, 0).to_vector();  // the blocked (inner > 1) path
    EXPECT_EQ(yc[0], 1.0);
    EXPECT_EQ(yc[3], 0.0);
    EXPECT_EQ(yc[1], 0.0);
    EXPECT_EQ(yc[4], 1.0);
  }
}

TEST(Softmax, BadDimThrows) {
  expect_throw_containing([] { softmax(Tensor::zeros({2, 3}), 2); }, {"softmax", "dim 2"});
  expect_throw_containing([] { log_softmax(Tensor::zeros({2, 3}), -3); }, {"log_softmax"});
}

// ------------------------------------------------------------------------------------------- attention

namespace {

// softmax(QKᵀ·scale + mask)·V with plain loops; fully masked rows give zeros.
std::vector<double> reference_attention(const Tensor& q, const Tensor& k, const Tensor& v, bool causal,
                                        const Tensor& pad, double scale) {
  const int64_t B = q.size(0), H = q.size(1), Tq = q.size(2), Tk = k.size(2), Dh = q.size(3), Dv = v.size(3);
  if (scale < 0) scale = 1.0 / std::sqrt(double(Dh));
  std::vector<double> out(B * H * Tq * Dv, 0.0);
  for (int64_t b = 0; b < B; ++b)
    for (int64_t h = 0; h < H; ++h)
      for (int64_t i = 0; i < Tq; ++i) {
        std::vector<double> s(Tk);
        std::vector<bool> ok(Tk);
        double m = -1e300;
        bool any = false;
        for (int64_t j = 0; j < Tk; ++j) {
          ok[j] = !(causal && j > i + (Tk - Tq)) && !(pad.defined() && pad.at({b, j}) != 0);
          if (!ok[j]) continue;
          double d = 0;
          for (int64_t e = 0; e < Dh; ++e) d += q.at({b, h, i, e}) * k.at({b, h, j, e});
          s[j] = d * scale;
          m = std::max(m, s[j]);
          any = true;
        }
        if (!any) continue;
        double z = 0;
        for (int64_t j = 0; j < Tk; ++j) z += ok[j] ? std::exp(s[j] - m) : 0.0;
        for (int64_t j = 0; j < Tk; ++j) {
          if (!ok[j]) continue;
          double p = std::exp(s[j] - m) / z;
          for (int64_t e = 0; e < Dv; ++e) out[((b * H + h) * Tq + i) * Dv + e] += p * v.at({b, h, j, e});
        }
      }
  return out;
}

void expect_close(const std::vector<double>& a, const std::vector<double>& b, double tol) {
  ASSERT_EQ(a.size(), b.size());
  double worst = 0;
  for (size_t i = 0; i < a.size(); ++i) worst = std::max(worst, std::abs(a[i] - b[i]));
  EXPECT_LT(worst, tol);
}

}  // namespace

TEST(Attention, ForwardMatchesReference) {
  for (DType dt : {DType::F64, DType::F32}) {
    Rng rng(21);
    const int64_t B = 2, H = 3, Tq = 4, Tk = 6, Dh = 5, Dv = 7;
    Tensor q = Tensor::randn({B, H, Tq, Dh}, rng, dt), k = Tensor::randn({B, H, Tk, Dh}, rng, dt);
    Tensor v = Tensor::randn({B, H, Tk, Dv}, rng, dt);
    Tensor pad =
        Tensor::from_vector({0, 0, 1, 0, 1, 0, 1, 1, 1, 1, 1, 1}, {B, Tk}, dt);  // batch 1 fully padded
    const double tol = dt == DType::F64 ? 1e-12 : 1e-5;
    for (bool causal : {false, true})
      for (bool masked : {false, true})
        for (double scale : {-1.0, 0.3}) {
          Tensor m = masked ? pad : Tensor();
          Tensor out = scaled_dot_product_attention(q, k, v, causal, m, scale);
          EXPECT_EQ(out.shape(), (Shape{B, H, Tq, Dv}));
          expect_close(out.to_vector(), reference_attention(q, k, v, causal, m, scale), tol);
        }
  }
}

TEST(Attention, OutputStorageIsTokenMajor) {
  Rng rng(22);
  Tensor q = Tensor::randn({2, 3, 4, 5}, rng), k = Tensor::randn({2, 3, 4, 5}, rng),
         v = Tensor::randn({2, 3, 4, 5}, rng);
  Tensor out = scaled_dot_product_attention(q, k, v);
  EXPECT_FALSE(out.is_contiguous());
  Tensor tok = out.permute({0, 2, 1, 3});
  EXPECT_TRUE(tok.is_contiguous());
  Tensor flat = tok.reshape({2, 4, 15});
  EXPECT_EQ(flat.raw_data(), out.raw_data());  // the reshape is a view, not a copy
  // flat[b, t, h·Dh + d] == out[b, h, t, d]
  for (int64_t h = 0; h < 3; ++h)
    for (int64_t d = 0; d < 5; ++d) EXPECT_EQ(flat.at({1, 2, h * 5 + d}), out.at({1, h, 2, d}));
}

TEST(Attention, GradientsNoMask) {
  Tensor q = leaf({2, 2, 3, 4}, 31), k = leaf({2, 2, 3, 4}, 32), v = leaf({2, 2, 3, 4}, 33);
  EXPECT_TRUE(gradcheck([&] { return scaled_dot_product_attention(q, k, v); }, {q, k, v}));
  EXPECT_TRUE(
      gradcheck([&] { return scaled_dot_product_attention(q, k, v, false, Tensor(), 0.7); }, {q, k, v}));
  // Same tensor as q, k and v: the three contributions add up in one buffer.
  EXPECT_TRUE(gradcheck([&] { return scaled_dot_product_attention(q, q, q); }, {q}));
  // Only some inputs require grad.
  Tensor kc = k.detach();
  EXPECT_TRUE(gradcheck([&] { return scaled_dot_product_attention(q, kc, v); }, {q, v}));
}

TEST(Attention, GradientsCausal) {
  Tensor q = leaf({1, 2, 4, 3}, 41), k = leaf({1, 2, 4, 3}, 42), v = leaf({1, 2, 4, 3}, 43);
  EXPECT_TRUE(gradcheck([&] { return scaled_dot_product_attention(q, k, v, true); }, {q, k, v}));
  // Tq < Tk: query i sees keys j <= i + 2.
  Tensor q2 = leaf({1, 2, 2, 3}, 44), k2 = leaf({1, 2, 4, 3}, 45), v2 = leaf({1, 2, 4, 2}, 46);
  EXPECT_TRUE(gradcheck([&] { return scaled_dot_product_attention(q2, k2, v2, true); }, {q2, k2, v2}));
  // Tq > Tk: the first queries see no key at all and give zeros.
  Tensor q3 = leaf({1, 1, 4, 3}, 47), k3 = leaf({1, 1, 2, 3}, 48), v3 = leaf({1, 1, 2, 3}, 49);
  Tensor o3 = scaled_dot_product_attention(q3, k3, v3, true);
  for (int64_t i = 0; i < 2; ++i)
    for (int64_t d = 0; d < 3; ++d) EXPECT_EQ(o3.at({0, 0, i, d}), 0.0);
  EXPECT_TRUE(gradcheck([&] { return scaled_dot_product_attention(q3, k3, v3, true); }, {q3, k3, v3}));
}

TEST(Attention, GradientsKeyPaddingWithFullyMaskedRow) {
  Tensor q = leaf({2, 2, 3, 4}, 51), k = leaf({2, 2, 4, 4}, 52), v = leaf({2, 2, 4, 4}, 53);
  // Batch 0 pads keys 1 and 3; batch 1 pads every key, so all its rows are fully masked.
  Tensor pad = Tensor::from_vector({0, 1, 0, 1, 1, 1, 1, 1}, {2, 4}, DType::F64);
  EXPECT_TRUE(gradcheck([&] { return scaled_dot_product_attention(q, k, v, false, pad); }, {q, k, v}));
  EXPECT_TRUE(gradcheck([&] { return scaled_dot_product_attention(q, k, v, true, pad); }, {q, k, v}));

  Tensor out = scaled_dot_product_attention(q, k, v, false, pad);
  for (double x : out.select(0, 1).contiguous().to_vector()) EXPECT_EQ(x, 0.0);
  q.clear_grad(), k.clear_grad(), v.clear_grad();
  Tensor g = Tensor::ones(out.shape(), DType::F64);
  out.backward(g);
  std::vector<double> dq1 = q.grad().select(0, 1).contiguous().to_vector();
  std::vector<double> dk1 = k.grad().select(0, 1).contiguous().to_vector();
  std::vector<double> dv1 = v.grad().select(0, 1).contiguous().to_vector();
  for (double x : dq1) EXPECT_EQ(x, 0.0);
  for (double x : dk1) EXPECT_EQ(x, 0.0);
  for (double x : dv1) EXPECT_EQ(x, 0.0);
  // Padded keys of batch 0 get no gradient either.
  for (int64_t h = 0; h < 2; ++h)
    for (int64_t d = 0; d < 4; ++d) {
      EXPECT_EQ(k.grad().at({0, h, 1, d}), 0.0);
      EXPECT_EQ(v.grad().at({0, h, 3, d}), 0.0);
    }
  for (double x : out.to_vector()) EXPECT_FALSE(std::isnan(x));
}

TEST(Attention, GradientsThroughFusedQkvViews) {
  // qkv (B,T,3,H,Dh) -> q/k/v = qkv.select(2, i).permute(0,2,1,3): strided (B,H,T,Dh) views.
  const int64_t B = 2, T = 3, H = 2, Dh = 3;
  Tensor qkv = leaf({B, T, 3, H, Dh}, 61);
  auto attn = [&](bool causal) {
    Tensor q = qkv.select(2, 0).permute({0, 2, 1, 3});
    Tensor k = qkv.select(2, 1).permute({0, 2, 1, 3});
    Tensor v = qkv.select(2, 2).permute({0, 2, 1, 3});
    EXPECT_FALSE(q.is_contiguous());
    return scaled_dot_product_attention(q, k, v, causal);
  };
  EXPECT_TRUE(gradcheck([&] { return attn(false); }, {qkv}));
  EXPECT_TRUE(gradcheck([&] { return attn(true); }, {qkv}));
  // Head dim not unit-stride: q/k/v gathered into scratch.
  Tensor qt = leaf({2, 2, Dh, 3}, 62);
  Tensor kt = leaf({2, 2, Dh, 3}, 63);
  auto attn_t = [&] {
    Tensor q = qt.transpose(2, 3), k = kt.transpose(2, 3);
    EXPECT_NE(q.strides()[3], 1);
    return scaled_dot_product_attention(q, k, k);
  };
  EXPECT_TRUE(gradcheck(attn_t, {qt, kt}));
  // Forward values through the views agree with contiguous copies.
  Tensor q = qkv.select(2, 0).permute({0, 2, 1, 3}), k = qkv.select(2, 1).permute({0, 2, 1, 3});
  Tensor v = qkv.select(2, 2).permute({0, 2, 1, 3});
  expect_close(scaled_dot_product_attention(q, k, v).to_vector(),
               scaled_dot_product_attention(q.contiguous(), k.contiguous(), v.contiguous()).to_vector(),
               1e-15);
  Tensor out = attn(false);
  EXPECT_TRUE(out.permute({0, 2, 1, 3}).is_contiguous());
}

TEST(Attention, LargerCaseThroughScalarLoss) {
  // The training shape class (T 11, several heads) in float64, reduced to a scalar for a cheap check.
  Tensor q = leaf({2, 3, 11, 8}, 71), k = leaf({2, 3, 11, 8}, 72), v = leaf({2, 3, 11, 8}, 73);
  Tensor padv = Tensor::from_vector(std::vector<double>{0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 1,  //
                                                        0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1},
                                    {2, 11}, DType::F64);
  EXPECT_TRUE(gradcheck([&] { return weighted_sum(scaled_dot_product_attention(q, k, v, true, padv), 5); },
                        {q, k, v}));
}

TEST(Attention, Float32MatchesFloat64Gradients) {
  // The float32 kernels (compile-time head dims 16/32/64, the generic width, more than 16 keys, the
  // in-register transpose and its scalar fallback) against the float64 path.
  struct Case {
    int64_t B, H, Tq, Tk, Dh, Dv;
    bool causal, pad;
  };
  for (const Case& c : {Case{4, 8, 11, 11, 32, 32, true, false}, Case{3, 2, 14, 14, 32, 32, false, true},
                        Case{2, 2, 7, 20, 16, 16, true, true}, Case{2, 1, 5, 33, 64, 64, false, true},
                        Case{2, 3, 6, 9, 24, 24, true, false}, Case{2, 2, 4, 18, 48, 20, false, true}}) {
    Rng rng(81);
    Tensor q64 = Tensor::randn({c.B, c.H, c.Tq, c.Dh}, rng, DType::F64);
    Tensor k64 = Tensor::randn({c.B, c.H, c.Tk, c.Dh}, rng, DType::F64);
    Tensor v64 = Tensor::randn({c.B, c.H, c.Tk, c.Dv}, rng, DType::F64);
    Tensor g64 = Tensor::randn({c.B, c.H, c.Tq, c.Dv}, rng, DType::F64);
    std::vector<double> padv(c.B * c.Tk, 0.0);
    for (int64_t b = 0; b < c.B; ++b)
      for (int64_t j = 0; j < c.Tk; ++j) padv[b * c.Tk + j] = (j + 2 * b) % 5 == 4;
    Tensor pad = c.pad ? Tensor::from_vector(padv, {c.B, c.Tk}) : Tensor();
    auto run = [&](DType dt) {
      Tensor q = q64.to(dt).clone().detach(), k = k64.to(dt).clone().detach(),
             v = v64.to(dt).clone().detach();
      q.set_requires_grad(), k.set_requires_grad(), v.set_requires_grad();
      Tensor out = scaled_dot_product_attention(q, k, v, c.causal, pad);
      std::vector<std::vector<double>> r{out.to_vector()};
      out.backward(g64.to(dt));
      r.push_back(q.grad().to_vector()), r.push_back(k.grad().to_vector()), r.push_back(v.grad().to_vector());
      return r;
    };
    auto ref = run(DType::F64), f = run(DType::F32);
    for (int t = 0; t < 4; ++t) {
      double worst = 0;
      for (size_t i = 0; i < ref[t].size(); ++i) worst = std::max(worst, std::abs(ref[t][i] - f[t][i]));
      EXPECT_LT(worst, 2e-4) << "tensor " << t << " Tq " << c.Tq << " Tk " << c.Tk << " Dh " << c.Dh;
    }
    // Inference (no history) gives the same output as the recording path.
    NoGradGuard ng;
    Tensor q = q64.to(DType::F32), k = k64.to(DType::F32), v = v64.to(DType::F32);
    EXPECT_EQ(scaled_dot_product_attention(q, k, v, c.causal, pad).to_vector(), f[0]);
  }
}

TEST(Attention, FreshAndExistingGradientBuffersAgree) {
  // The backward writes straight into gradient buffers it creates; with q = k = v all three contributions
  // share one buffer and must still add up exactly as into a pre-zeroed one.
  Rng rng(92);
  Tensor x = Tensor::randn({2, 3, 11, 32}, rng), g = Tensor::randn({2, 3, 11, 32}, rng);
  Tensor a = x.clone().detach(), b = x.clone().detach();
  a.set_requires_grad(), b.set_requires_grad();
  b.set_grad(Tensor::zeros(b.shape()));
  scaled_dot_product_attention(a, a, a, true).backward(g);
  scaled_dot_product_attention(b, b, b, true).backward(g);
  EXPECT_EQ(a.grad().to_vector(), b.grad().to_vector());
  // Layer norm likewise.
  Tensor y = Tensor::randn({5, 40}, rng), gy = Tensor::randn({5, 40}, rng), w = Tensor::randn({40}, rng);
  Tensor ya = y.clone().detach(), yb = y.clone().detach();
  ya.set_requires_grad(), yb.set_requires_grad();
  yb.set_grad(Tensor::zeros(yb.shape()));
  layer_norm(ya, w, Tensor()).backward(gy);
  layer_norm(yb, w, Tensor()).backward(gy);
  EXPECT_EQ(ya.grad().to_vector(), yb.grad().to_vector());
}

TEST(Attention, ResultsDoNotDependOnThreadCount) {
  Rng rng(91);
  Tensor q = Tensor::randn({8, 8, 11, 32}, rng), k = Tensor::randn({8, 8, 11, 32}, rng);
  Tensor v = Tensor::randn({8, 8, 11, 32}, rng), g = Tensor::randn({8, 8, 11, 32}, rng);
  auto run = [&](int threads) {
    const int saved = omp_get_max_threads();
    omp_set_num_threads(threads);
    Tensor qq = q.clone().detach(), kk = k.clone().detach(), vv = v.clone().detach();
    qq.set_requires_grad(), kk.set_requires_grad(), vv.set_requires_grad();
    Tensor out = scaled_dot_product_attention(qq, kk, vv, true);
    out.backward(g);
    omp_set_num_threads(saved);
    return std::vector<std::vector<double>>{out.to_vector(), qq.grad().to_vector(), kk.grad().to_vector(),
                                            vv.grad().to_vector()};
  };
  EXPECT_EQ(run(1), run(3));
}

TEST(Attention, ErrorsNameOpAndShapes) {
  Tensor q = Tensor::zeros({2, 2, 3, 4}), k = Tensor::zeros({2, 2, 5, 6}), v = Tensor::zeros({2, 2, 5, 6});
  expect_throw_containing([&] { scaled_dot_product_attention(q, k, v); },
                          {"scaled_dot_product_attention", "head dim", "(2,2,3,4)", "(2,2,5,6)"});
  Tensor k2 = Tensor::zeros({2, 2, 5, 4}), v2 = Tensor::zeros({2, 2, 5, 4});
  expect_throw_containing(
      [&] {
        scaled_dot_product_attention(q, k2, v2, false, Tensor::zeros({2, 3}));
      },
      {"scaled_dot_product_attention", "key_padding_mask", "(2,3)", "(2,5)"});
  expect_throw_containing(
      [&] {
        scaled_dot_product_attention(q, k2, Tensor::zeros({2, 2, 4, 4}));
      },
      {"scaled_dot_product_attention", "(2,2,4,4)"});
  expect_throw_containing([&] { scaled_dot_product_attention(q.select(0, 0), k2, v2); },
                          {"scaled_dot_product_attention", "4-d", "(2,3,4)"});
  expect_throw_containing(
      [&] {
        scaled_dot_product_attention(Tensor::zeros({3, 2, 3, 4}), k2, v2);
      },
      {"scaled_dot_product_attention", "(3,2,3,4)"});
}
