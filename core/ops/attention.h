#pragma once
// Scaled dot-product attention for the small sequences of the world model (tens of tokens), computed per
// (batch, head) pair directly rather than through batched GEMMs.
#include "core/tensor.h"

namespace wm {

// q (B,H,Tq,Dh), k (B,H,Tk,Dh), v (B,H,Tk,Dv), any strides (typically permuted views of a fused qkv
// projection (B,T,3,H,Dh)).
//   out[b,h,i] = Σ_j softmax_j(scale · q_i·k_j + mask_ij) v_j
// causal: query i attends keys j <= i + (Tk - Tq). key_padding_mask: undefined or (B,Tk), nonzero marks a
// padded key that no query attends (as PyTorch's key_padding_mask True). scale < 0 means 1/sqrt(Dh).
// A query row whose keys are all masked yields zeros (and zero gradients), not NaN.
// Returns (B,H,Tq,Dv) whose storage is laid out as (B,Tq,H,Dv) contiguous: out.permute({0,2,1,3}) is
// contiguous and its reshape to (B,Tq,H·Dv) is free.
Tensor scaled_dot_product_attention(const Tensor& q, const Tensor& k, const Tensor& v, bool causal = false,
                                    const Tensor& key_padding_mask = Tensor(), double scale = -1.0);

// Multi-head self-attention on a fused projection: qkv (B,T,3·D) holds q | k | v, each D = heads·Dh wide with
// head h in columns [h·Dh, (h+1)·Dh) -> (B,T,D) with the heads merged. The same as splitting qkv into
// (B,H,T,Dh) views and calling scaled_dot_product_attention, without materializing the split or the merge
// in either direction (its backward writes dq, dk, dv straight into qkv's gradient).
Tensor self_attention_qkv(const Tensor& qkv, int heads, bool causal = false,
                          const Tensor& key_padding_mask = Tensor());

}  // namespace wm
