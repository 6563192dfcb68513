#pragma once
// Branch-free elementary functions that GCC vectorizes inside `#pragma omp simd` loops. glibc's expf and
// erff are scalar calls, and GELU/softmax over transformer activations would spend most of their time
// there. float versions are accurate to a few ulp; double versions defer to libm (gradient checks).
// Also: GELU and its derivative over whole rows (AVX-512 table kernels), and the streaming-store and
// prefetch helpers of the memory-bound adapter kernels.
#include <cmath>
#include <cstdint>
#include <cstring>
#if defined(__AVX512F__)
#include <immintrin.h>
#endif

namespace wm::simd {

#pragma omp declare simd
inline float exp(float x) {
  x = x < -87.33654f ? -87.33654f : (x > 88.72283f ? 88.72283f : x);
  float n = __builtin_rintf(x * 1.44269504088896341f);
  float r = x - n * 0.693359375f + n * 2.12194440e-4f;  // ln2 split into hi + lo
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  int32_t bits = (int32_t(n) + 127) << 23;
  float scale;
  std::memcpy(&scale, &bits, 4);
  return p * scale;
}
inline double exp(double x) { return std::exp(x); }

// erf via the complementary function erfc(z) = t·exp(−z² + P(t)), t = 1/(1 + z/2) (Numerical Recipes
// erfcc, fractional error below 1.2e-7 for every z ≥ 0).
#pragma omp declare simd
inline float erf(float x) {
  float z = x < 0 ? -x : x;
  float t = 1.0f / (1.0f + 0.5f * z);
  float p = 0.17087277f;
  p = p * t - 0.82215223f;
  p = p * t + 1.48851587f;
  p = p * t - 1.13520398f;
  p = p * t + 0.27886807f;
  p = p * t - 0.18628806f;
  p = p * t + 0.09678418f;
  p = p * t + 0.37409196f;
  p = p * t + 1.00002368f;
  p = p * t - 1.26551223f;
  float erfc = t * exp(-z * z + p);
  float r = 1.0f - erfc;
  return x < 0 ? -r : r;
}
inline double erf(double x) { return std::erf(x); }

#pragma omp declare simd
inline float tanh(float x) {
  // tanh(x) = 1 - 2/(exp(2x)+1), saturating cleanly at ±1 for large |x|.
  float e = exp(2.0f * x);
  return 1.0f - 2.0f / (e + 1.0f);
}
inline double tanh(double x) { return std::tanh(x); }

#pragma omp declare simd
inline float sigmoid(float x) { return 1.0f / (1.0f + exp(-x)); }
inline double sigmoid(double x) { return 1.0 / (1.0 + std::exp(-x)); }

// Exact GELU x·Φ(x) (Φ from erf, not the tanh approximation) and its derivative Φ(x) + x·φ(x).
// double: libm, for gradient checks.
inline double gelu(double x) { return 0.5 * x * (1.0 + std::erf(x * 0.70710678118654752440)); }
inline double gelu_grad(double x) {
  return 0.5 * (1.0 + std::erf(x * 0.70710678118654752440)) +
         x * 0.39894228040143267794 * std::exp(-0.5 * x * x);
}

// float: with a = |x|, gelu(x) = x·(1 − G(a)) for x ≥ 0 and x·G(a) below, gelu'(x) = 1 − D(a) or D(a), where
// G(a) = Φ(−a) and D(a) = Φ(−a) − a·φ(a). Both are tabulated on [0, 6) as 32 quartics in the position
// u ∈ [0, 1) within the piece (mpmath.chebyfit of degree 4 per piece; absolute error below 5e-8 evaluated
// in float, so gelu is within 1.1e-7·max(1, |gelu|) of the erf definition over all floats); beyond 6 both
// are below 1e-9 and taken as 0. An evaluation is about 15 vector instructions (5 of them permutes from
// register-resident tables), a third of the erf-and-exp route, which made GELU the adapter's largest
// non-GEMM cost.
namespace detail {
// kGeluPieces[f][k][i]: coefficient of u^(4−k) in piece i of G (f = 0) and D (f = 1).
alignas(64) inline constexpr float kGeluPieces[2][5][32] = {
    {
        {-5.725599530e-06f, -1.619430556e-05f, -2.394885072e-05f, -2.788709634e-05f, -2.774705431e-05f,
         -2.408286800e-05f, -1.803612103e-05f, -1.099334406e-05f, -4.242711190e-06f, 1.276321908e-06f,
         5.083250423e-06f,  7.131358956e-06f,  7.689849231e-06f,  7.190410066e-06f,  6.088001948e-06f,
         4.765445309e-06f,  3.489183258e-06f,  2.407198167e-06f,  1.572536322e-06f,  9.761158362e-07f,
         5.772037887e-07f,  3.257875629e-07f,  1.757854680e-07f,  9.078351734e-08f,  4.492005545e-08f,
         2.131284988e-08f,  9.703119967e-09f,  4.241356975e-09f,  1.780902363e-09f,  7.186308701e-10f,
         2.787830433e-10f,  1.040077279e-10f},
        {4.432793842e-04f,  4.197728713e-04f,  3.539302175e-04f,  2.568507587e-04f,  1.440720500e-04f,
         3.213625080e-05f,  -6.472670123e-05f, -1.369667582e-04f, -1.806770160e-04f, -1.971607616e-04f,
         -1.914907770e-04f, -1.706363420e-04f, -1.417079084e-04f, -1.106910237e-04f, -8.180678957e-05f,
         -5.743479348e-05f, -3.841694777e-05f, -2.453376485e-05f, -1.498346598e-05f, -8.762472738e-06f,
         -4.911966679e-06f, -2.641577994e-06f, -1.363805533e-06f, -6.763555077e-07f, -3.223628842e-07f,
         -1.477220352e-07f, -6.510786538e-08f, -2.760874093e-08f, -1.126690587e-08f, -4.426019268e-09f,
         -1.674041020e-09f, -6.097423984e-10f},
        {-1.777498230e-06f, 1.290456278e-03f, 2.450198875e-03f, 3.367068735e-03f, 3.970335434e-03f,
         4.237200565e-03f,  4.190985117e-03f, 3.890773827e-03f, 3.416011982e-03f, 2.850243811e-03f,
         2.267608740e-03f,  1.724279285e-03f, 1.255338151e-03f, 8.762028664e-04f, 5.869322651e-04f,
         3.776297109e-04f,  2.335208605e-04f, 1.388675701e-04f, 7.944848712e-05f, 4.374642279e-05f,
         2.319044077e-05f,  1.183865253e-05f, 5.821343588e-06f, 2.757777862e-06f, 1.258886694e-06f,
         5.538245452e-07f,  2.348415583e-07f, 9.599469330e-08f, 3.782993772e-08f, 1.437413974e-08f,
         5.266515938e-09f,  1.860775742e-09f},
        {-7.480145563e-02f, -7.349810605e-02f, -6.972270710e-02f, -6.385638038e-02f, -5.646330253e-02f,
         -4.820145266e-02f, -3.972700170e-02f, -3.161136101e-02f, -2.428467345e-02f, -1.801162624e-02f,
         -1.289748647e-02f, -8.916381395e-03f, -5.951185599e-03f, -3.834860320e-03f, -2.385759676e-03f,
         -1.432962465e-03f, -8.309479045e-04f, -4.652040883e-04f, -2.514455024e-04f, -1.312123524e-04f,
         -6.610524945e-05f, -3.215343876e-05f, -1.509902941e-05f, -6.845428426e-06f, -2.996278021e-06f,
         -1.266173813e-06f, -5.165759264e-07f, -2.034719228e-07f, -7.737562664e-08f, -2.840750603e-08f,
         -1.006911149e-08f, -3.445705705e-09f},
        {4.999999956e-01f, 4.256343081e-01f, 3.538302309e-01f, 2.868877010e-01f, 2.266273531e-01f,
         1.742507138e-01f, 1.302945198e-01f, 9.467574580e-02f, 6.680720375e-02f, 4.575362686e-02f,
         3.039636296e-02f, 1.958007931e-02f, 1.222447267e-02f, 7.394606790e-03f, 4.332447875e-03f,
         2.457900653e-03f, 1.349897558e-03f, 7.175419063e-04f, 3.690781689e-04f, 1.836697565e-04f,
         8.841715658e-05f, 4.116738697e-05f, 1.853669184e-05f, 8.070918652e-06f, 3.397659687e-06f,
         1.382806739e-06f, 5.440390179e-07f, 2.068955320e-07f, 7.604894302e-08f, 2.701639512e-08f,
         9.275285108e-09f, 3.077289945e-09f},
    },
    {
        {-3.424879043e-05f, -9.495160791e-05f, -1.345713169e-04f, -1.458942381e-04f, -1.294189416e-04f,
         -9.243323339e-05f, -4.610254125e-05f, -1.809762861e-06f, 3.192214992e-05f,  5.103444116e-05f,
         5.587151877e-05f,  4.988225393e-05f,  3.782218004e-05f,  2.415349621e-05f,  1.206045614e-05f,
         3.159776611e-06f,  -2.264612831e-06f, -4.773987097e-06f, -5.276322891e-06f, -4.660866383e-06f,
         -3.606512208e-06f, -2.534449439e-06f, -1.647358686e-06f, -1.000996930e-06f, -5.725201683e-07f,
         -3.096735794e-07f, -1.589451111e-07f, -7.761157674e-08f, -3.612424478e-08f, -1.605254220e-08f,
         -6.818869741e-09f, -2.771778020e-09f},
        {1.782959515e-03f,  1.641191443e-03f,  1.253241541e-03f,  7.057442008e-04f,  1.142944014e-04f,
         -4.081646475e-04f, -7.789492474e-04f, -9.611592696e-04f, -9.641898451e-04f, -8.317594989e-04f,
         -6.235712794e-04f, -3.974215962e-04f, -1.967465758e-04f, -4.554240483e-05f, 5.023834002e-05f,
         9.737408725e-05f,  1.089812425e-04f,  9.914634288e-05f,  7.957076138e-05f,  5.823711816e-05f,
         3.953669575e-05f,  2.514742546e-05f,  1.508245987e-05f,  8.567528581e-06f,  4.624117575e-06f,
         2.377007874e-06f,  1.165905679e-06f,  5.464658646e-07f,  2.450436891e-07f,  1.052271200e-07f,
         4.330803051e-08f,  1.709480148e-08f},
        {-1.060888473e-05f, 5.113967088e-03f,  9.455536777e-03f,  1.240428798e-02f,  1.365121487e-02f,
         1.322900751e-02f,  1.146425587e-02f,  8.864533058e-03f,  5.980690802e-03f,  3.285632571e-03f,
         1.098114896e-03f,  -4.391839832e-04f, -1.335870797e-03f, -1.703411498e-03f, -1.698878338e-03f,
         -1.478579406e-03f, -1.169200804e-03f, -8.566399770e-04f, -5.880124425e-04f, -3.807737193e-04f,
         -2.337029214e-04f, -1.363991500e-04f, -7.588691394e-05f, -4.032136967e-05f, -2.049022331e-05f,
         -9.970214875e-06f, -4.649630560e-06f, -2.079826595e-06f, -8.929234839e-07f, -3.681461077e-07f,
         -1.458313349e-07f, -5.552440973e-08f},
        {-1.496020310e-01f, -1.444116116e-01f, -1.296403298e-01f, -1.075082923e-01f, -8.116646700e-02f,
         -5.403907682e-02f, -2.917534312e-02f, -8.767975898e-03f, 6.070590449e-03f,  1.526733582e-02f,
         1.954766935e-02f,  2.009680897e-02f,  1.822576451e-02f,  1.511506766e-02f,  1.166818849e-02f,
         8.469331592e-03f,  5.816880872e-03f,  3.796324432e-03f,  2.361362766e-03f,  1.402933056e-03f,
         7.974505458e-04f,  4.342306285e-04f,  2.267405624e-04f,  1.136285253e-04f,  5.468751310e-05f,
         2.529155929e-05f,  1.124488542e-05f,  4.808406066e-06f,  1.978171083e-06f,  7.832004624e-07f,
         2.984980677e-07f,  1.095390324e-07f},
        {4.999999735e-01f,  3.521359974e-01f,  2.143845620e-01f,  9.531843037e-02f,  7.742886595e-04f,
         -6.675605952e-02f, -1.080666909e-01f, -1.266027957e-01f, -1.274691813e-01f, -1.163501528e-01f,
         -9.857790556e-02f, -7.849982559e-02f, -5.918974920e-02f, -4.245879045e-02f, -2.906853259e-02f,
         -1.903693059e-02f, -1.194564880e-02f, -7.191254093e-03f, -4.157197706e-03f, -2.309552487e-03f,
         -1.233816089e-03f, -6.341374505e-04f, -3.136923046e-04f, -1.494030490e-04f, -6.852902506e-05f,
         -3.027993061e-05f, -1.289113264e-05f, -5.288852651e-06f, -2.091385850e-06f, -7.972027679e-07f,
         -2.929664324e-07f, -1.038072831e-07f},
    },
};
constexpr float kGeluScale = 32.0f / 6.0f, kGeluLast = 31.999998f, kGeluEnd = 6.0f;

// G (f = 0) or D (f = 1) at a = |x|, scalar: the same operations as the vector path below.
inline float gelu_piece(int f, float a) {
  if (!(a < kGeluEnd)) return a == a ? 0.0f : a;  // NaN stays NaN
  const float t = std::fmin(a * kGeluScale, kGeluLast), fl = std::floor(t), u = t - fl;
  const int i = int(fl);
  const float(&c)[5][32] = kGeluPieces[f];
  float p = c[0][i];
  for (int k = 1; k < 5; ++k) p = std::fma(p, u, c[k][i]);
  return p;
}
}  // namespace detail

inline float gelu(float x) {
  const float g = detail::gelu_piece(0, std::fabs(x));
  return x * (x < 0 ? g : 1.0f - g);
}
inline float gelu_grad(float x) {
  const float d = detail::gelu_piece(1, std::fabs(x));
  return x < 0 ? d : 1.0f - d;
}

#if defined(__AVX512F__)
namespace detail {
struct GeluTable {
  __m512 lo[5], hi[5];  // entries 0–15 and 16–31 of each coefficient row
  explicit GeluTable(int f) {
    for (int k = 0; k < 5; ++k) {
      lo[k] = _mm512_load_ps(kGeluPieces[f][k]);
      hi[k] = _mm512_load_ps(kGeluPieces[f][k] + 16);
    }
  }
  // G or D at x (any sign); 0 where |x| >= 6.
  __m512 at(__m512 x) const {
    // The all-lanes maskz forms: GCC 12's unmasked ones trip -Wmaybe-uninitialized in its own headers.
    const __mmask16 all = 0xffff;
    const __m512 a = _mm512_abs_ps(x);
    const __m512 t =
        _mm512_maskz_min_ps(all, _mm512_mul_ps(a, _mm512_set1_ps(kGeluScale)), _mm512_set1_ps(kGeluLast));
    const __m512 fl = _mm512_maskz_roundscale_ps(all, t, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
    const __m512 u = _mm512_sub_ps(t, fl);
    const __m512i i = _mm512_maskz_cvttps_epi32(all, fl);
    __m512 p = _mm512_permutex2var_ps(lo[0], i, hi[0]);
    for (int k = 1; k < 5; ++k) p = _mm512_fmadd_ps(p, u, _mm512_permutex2var_ps(lo[k], i, hi[k]));
    // a >= 6 -> 0; NaN compares false and keeps p, and x·(…) below carries the NaN.
    return _mm512_mask_blend_ps(_mm512_cmp_ps_mask(a, _mm512_set1_ps(kGeluEnd), _CMP_GE_OQ), p,
                                _mm512_setzero_ps());
  }
};
// x < 0 ? v : 1 − v
inline __m512 gelu_side(__m512 x, __m512 v) {
  return _mm512_mask_blend_ps(_mm512_cmp_ps_mask(x, _mm512_setzero_ps(), _CMP_LT_OQ),
                              _mm512_sub_ps(_mm512_set1_ps(1.0f), v), v);
}
}  // namespace detail
#endif

// Asks for the cache lines of n elements at p (software prefetch).
template <class T>
inline void prefetch(const T* p, int64_t n) {
  const char* c = reinterpret_cast<const char*>(p);
  for (int64_t off = 0; off < n * int64_t(sizeof(T)); off += 64) __builtin_prefetch(c + off, 0, 3);
}

// Tensors far larger than the caches (the adapter's 32x32 activations are 0.2 GB) are written with
// non-temporal stores: a normal store first reads the line it overwrites, a third of the traffic of an
// elementwise pass. Below this many bytes the output is better left in cache for its consumer.
constexpr int64_t kStreamBytes = int64_t(16) << 20;

// dst[i] = src[i] for i < n, bypassing the caches where dst is 64-byte aligned (else a plain copy). The
// stores are weakly ordered: the caller's parallel region must end with stream_fence() on each thread.
inline void stream_copy(const float* src, float* dst, int64_t n) {
#if defined(__AVX512F__)
  if (reinterpret_cast<uintptr_t>(dst) % 64 == 0) {
    int64_t i = 0;
    for (; i + 16 <= n; i += 16) _mm512_stream_ps(dst + i, _mm512_loadu_ps(src + i));
    for (; i < n; ++i) dst[i] = src[i];
    return;
  }
#endif
  std::memcpy(dst, src, size_t(n) * sizeof(float));
}
inline void stream_copy(const double* src, double* dst, int64_t n) {
  std::memcpy(dst, src, size_t(n) * sizeof(double));
}
inline void stream_fence() {
#if defined(__AVX512F__)
  _mm_sfence();
#endif
}

// y[i] = gelu(x[i]) for i < n; y may be x.
inline void gelu(const double* x, double* y, int64_t n) {
  for (int64_t i = 0; i < n; ++i) y[i] = gelu(x[i]);
}
inline void gelu(const float* x, float* y, int64_t n) {
#if defined(__AVX512F__)
  const detail::GeluTable tab(0);
  for (int64_t i = 0; i < n; i += 16) {
    const __mmask16 m = n - i >= 16 ? __mmask16(0xffff) : __mmask16((1u << (n - i)) - 1);
    const __m512 v = _mm512_maskz_loadu_ps(m, x + i);
    _mm512_mask_storeu_ps(y + i, m, _mm512_mul_ps(v, detail::gelu_side(v, tab.at(v))));
  }
#else
  for (int64_t i = 0; i < n; ++i) y[i] = gelu(x[i]);
#endif
}

// out[i] = g[i]·gelu'(x[i]) for i < n, or out[i] += that when `accumulate`; out may be x or g.
inline void gelu_grad(const double* x, const double* g, double* out, int64_t n, bool accumulate) {
  for (int64_t i = 0; i < n; ++i) {
    const double d = g[i] * gelu_grad(x[i]);
    out[i] = accumulate ? out[i] + d : d;
  }
}
inline void gelu_grad(const float* x, const float* g, float* out, int64_t n, bool accumulate) {
#if defined(__AVX512F__)
  const detail::GeluTable tab(1);
  for (int64_t i = 0; i < n; i += 16) {
    const __mmask16 m = n - i >= 16 ? __mmask16(0xffff) : __mmask16((1u << (n - i)) - 1);
    const __m512 v = _mm512_maskz_loadu_ps(m, x + i);
    const __m512 d = _mm512_mul_ps(_mm512_maskz_loadu_ps(m, g + i), detail::gelu_side(v, tab.at(v)));
    _mm512_mask_storeu_ps(out + i, m, accumulate ? _mm512_add_ps(_mm512_maskz_loadu_ps(m, out + i), d) : d);
  }
#else
  for (int64_t i = 0; i < n; ++i) {
    const float d = g[i] * gelu_grad(x[i]);
    out[i] = accumulate ? out[i] + d : d;
  }
#endif
}

}  // namespace wm::simd
