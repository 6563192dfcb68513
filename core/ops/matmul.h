#pragma once
// Matrix products on top of wm::gemm, with backward.
#include "core/tensor.h"

namespace wm {

// a (...,M,K) · b (...,K,N) -> (...,M,N); batch dims broadcast as in NumPy. Both operands at least 2-d.
Tensor matmul(const Tensor& a, const Tensor& b);
// x (...,C_in), w (C_out,C_in), bias (C_out) or undefined -> (...,C_out) = x·wᵀ + bias, one fused op.
Tensor linear(const Tensor& x, const Tensor& w, const Tensor& bias);

}  // namespace wm
