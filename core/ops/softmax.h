#pragma once
// Softmax and log-softmax along any dimension, numerically stable (the maximum is subtracted first).
#include "core/tensor.h"

namespace wm {

Tensor softmax(const Tensor& x, int dim);
Tensor log_softmax(const Tensor& x, int dim);

}  // namespace wm
