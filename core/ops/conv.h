#pragma once
// 2-D convolution over NCHW tensors (cross-correlation, as in PyTorch), differentiable in x, w and bias.
//
// General path: im2col + GEMM per sample and group. Fast paths (same results up to rounding):
//   * pointwise (1x1, stride 1, no padding): the sample itself is the column matrix, one GEMM per sample;
//   * depthwise 3x3 (groups == C_in == C_out, stride 1 or 2, padding 1): direct vectorized loops.
// Weight and bias gradients are summed over fixed chunks of the batch and combined in a fixed order, so
// results do not depend on the thread count.
#include "core/tensor.h"

namespace wm {

// x (N,C_in,H,W), w (C_out,C_in/groups,kH,kW), bias (C_out) or undefined -> (N,C_out,H_out,W_out) with
// H_out = (H + 2·padding − kH) / stride + 1 (likewise W_out).
Tensor conv2d(const Tensor& x, const Tensor& w, const Tensor& bias, int stride = 1, int padding = 0,
              int groups = 1);
// The same with separate vertical and horizontal stride and padding.
Tensor conv2d(const Tensor& x, const Tensor& w, const Tensor& bias, int stride_h, int stride_w, int pad_h,
              int pad_w, int groups);

}  // namespace wm
