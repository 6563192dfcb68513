#pragma once
// Linear layers for a handful of rows (the runtime's 1–14 tokens at batch 1). The generic GEMM packs the
// weight matrix on every call, which at M ≤ 14 costs as much as the product itself; here the weights are
// packed once, at model load, into the micro-kernel's panel layout and each call streams them exactly once.
// x (M,K), weights packed from (N,K) (nn::Linear) or (K,N), y (M,N).
#include <cstdint>
#include <vector>

namespace wm::nn::inference {

class PackedLinear {
 public:
  static constexpr int kPanel = 32;  // output columns per panel (two AVX-512 vectors)
  static constexpr int kRows = 14;   // rows per register tile

  PackedLinear() = default;
  // w (N,K) row-major when `w_is_out_by_in` (nn::Linear's layout), else (K,N); bias (N) or nullptr.
  PackedLinear(const float* w, bool w_is_out_by_in, const float* bias, int64_t K, int64_t N);
  // y (M,N) = x (M,K) · Wᵀ + b, rows `ldx` and `ldy` floats apart. Threads over panels when large enough.
  void forward(const float* x, int64_t M, int64_t ldx, float* y, int64_t ldy) const;
  void forward(const float* x, int64_t M, float* y) const { forward(x, M, K_, y, N_); }
  // The same product shared by the calling thread team: every thread of the enclosing parallel region must
  // call it (an orphaned `omp for` over the panels, with its barrier at the end). Outside a parallel region
  // it runs on the calling thread. gelu: y = gelu(x · Wᵀ + b), each thread on the panels it computed.
  void forward_team(const float* x, int64_t M, float* y, bool gelu = false) const;
  int64_t in() const { return K_; }
  int64_t out() const { return N_; }
  bool empty() const { return N_ == 0; }

 private:
  int64_t K_ = 0, N_ = 0;
  std::vector<float> panels_;  // (ceil(N/32), K, 32), zero-padded past N
  std::vector<float> bias_;    // (ceil(N/32)·32), zero-padded
};

}  // namespace wm::nn::inference
