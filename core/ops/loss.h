#pragma once
// Regression losses and reductions used by the world-model objectives. Losses return a 0-d tensor holding
// the mean over all elements; gradients flow to both operands when they require grad.
#include "core/tensor.h"

namespace wm {

// pred and target of the same shape (no broadcasting).
Tensor mse_loss(const Tensor& pred, const Tensor& target);
// PyTorch's SmoothL1: 0.5·d²/beta where |d| < beta, |d| - 0.5·beta elsewhere (d = pred - target); beta == 0
// is the L1 loss.
Tensor smooth_l1_loss(const Tensor& pred, const Tensor& target, double beta = 1.0);
// Σ a·b / max(|a|·|b|, eps) along `dim` for same-shape a and b; the result drops `dim`.
Tensor cosine_similarity(const Tensor& a, const Tensor& b, int dim = -1, double eps = 1e-8);
// Σ x·mask / max(Σ mask broadcast to x, 1e-12), a 0-d tensor. mask broadcasts to x and gets no gradient.
Tensor masked_mean(const Tensor& x, const Tensor& mask);

}  // namespace wm
