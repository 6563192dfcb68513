#pragma once
// Layer normalization over the last dimension, fused forward and backward.
#include "core/tensor.h"

namespace wm {

// x (..., C); weight and bias (C,) or undefined (no affine term). Normalizes each row of C values with
// its mean and biased variance: y = (x - mean) / sqrt(var + eps) * weight + bias.
Tensor layer_norm(const Tensor& x, const Tensor& weight, const Tensor& bias, double eps = 1e-5);

}  // namespace wm
