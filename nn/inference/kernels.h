#pragma once
// Forward-only kernels on raw float buffers for the deployment runtime: no Tensor, no tape, no allocation.
// Each computes what the training op of the same name computes (core/ops/*), so the runtime's outputs equal
// the training modules' up to float summation order; tests/test_runtime_model.cpp holds them to that.
// Dimension names: rows M, in features K, out features N, channels C, spatial side S, tokens L, width D.
#include <cstdint>

namespace wm::nn::inference {

// (Linear layers: nn/inference/packed_linear.h, with their weights packed once at load.)

// y (M,C) = LayerNorm(x (M,C)) · w + b (biased variance, as torch). y may equal x.
void layer_norm(const float* x, int64_t M, int64_t C, const float* w, const float* b, float eps, float* y);

// x (n) = gelu(x) in place, exact (erf) GELU.
void gelu_inplace(float* x, int64_t n);

// x (n) += y (n).
void add_inplace(float* x, const float* y, int64_t n);

// Multi-head self-attention on a fused projection: qkv (L, 3D) holds q | k | v with head h in columns
// [h·Dh, (h+1)·Dh) of each; out (q_end − q_begin, D) with the heads merged, for the query tokens
// [q_begin, q_end) only (a last layer whose other outputs nobody reads). causal: token i sees tokens j ≤ i.
// Heads [head_begin, head_end) only (the threads of a team share the heads out); scores: scratch of at least
// L floats per head of the range.
void self_attention(const float* qkv, int64_t L, int64_t D, int heads, bool causal, int64_t q_begin,
                    int64_t q_end, float* out, float* scores, int head_begin, int head_end);

// Depthwise 3×3 convolution, padding 1: x (C,S,S), w (C,1,3,3), b (C) -> y (C,S_out,S_out) with
// S_out = (S − 1)/stride + 1.
void depthwise_conv3x3(const float* x, int64_t C, int64_t S, int stride, const float* w, const float* b,
                       float* y);

// Pointwise (1×1) convolution: x (C_in,P), w (C_out,C_in), b (C_out) -> y (C_out,P).
void pointwise_conv(const float* x, int64_t C_in, int64_t P, const float* w, const float* b, int64_t C_out,
                    float* y);

// y (C,P) = gelu(GroupNorm(x (C,P))) with `groups` groups of C/groups channels, affine (w, b). y may equal x.
void group_norm_gelu(const float* x, int64_t C, int64_t P, int groups, const float* w, const float* b,
                     float eps, float* y);

// Adaptive average pooling x (C,S,S) -> y (C,p,p): cell i covers [⌊i·S/p⌋, ⌈(i+1)·S/p⌉), as torch.
void adaptive_avg_pool(const float* x, int64_t C, int64_t S, int64_t p, float* y);

// The mask's shape summary of nn::MaskMoments: mask (S,S) -> y (7), sums in double.
void mask_moments(const float* mask, int64_t S, float* y);

}  // namespace wm::nn::inference
