#pragma once
// Group normalization (Wu & He, 2018), alone or followed by GELU; differentiable in x, weight and bias.
#include "core/tensor.h"

namespace wm {

// x (N,C,*) with C divisible by `groups`; weight, bias (C) or undefined (no affine transform). Each
// sample's channels are split into `groups` consecutive groups and every group is normalized over its
// (C/groups, *) elements with the biased variance: y = (x − mean)/sqrt(var + eps)·weight[c] + bias[c].
Tensor group_norm(const Tensor& x, int groups, const Tensor& weight, const Tensor& bias, double eps = 1e-5);

// gelu(group_norm(x, groups, weight, bias, eps)) in one op: the same values, but the normalized tensor
// and its gradient are never materialized (the adapter's GroupNorm + GELU are bound by memory traffic).
Tensor group_norm_gelu(const Tensor& x, int groups, const Tensor& weight, const Tensor& bias,
                       double eps = 1e-5);

}  // namespace wm
