#pragma once
// Branch-free elementary functions that GCC vectorizes inside `#pragma omp simd` loops. glibc's expf and
// erff are scalar calls, and GELU/softmax over transformer activations would spend most of their time
// there. float versions are accurate to a few ulp; double versions defer to libm (gradient checks).
#include <cmath>
#include <cstdint>
#include <cstring>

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

// Exact GELU x·Φ(x) and its derivative Φ(x) + x·φ(x), shared by the gelu op and the fused GroupNorm+GELU
// so that both give the same values.
template <class T>
inline T gelu(T x) {
  return T(0.5) * x * (T(1) + erf(x * T(0.70710678118654752440)));
}
template <class T>
inline T gelu_grad(T x) {
  const T cdf = T(0.5) * (T(1) + erf(x * T(0.70710678118654752440)));
  return cdf + x * T(0.39894228040143267794) * exp(T(-0.5) * x * x);
}

}  // namespace wm::simd
