#pragma once
// Pooling over the two trailing (spatial) dimensions; differentiable.
#include "core/tensor.h"

namespace wm {

// x (N,C,H,W) or (C,H,W) -> (N,C,out_h,out_w) (resp. (C,out_h,out_w)). Output cell (i,j) averages rows
// [floor(i·H/out_h), ceil((i+1)·H/out_h)) and likewise columns, as PyTorch's adaptive_avg_pool2d; when
// out_h divides H (and out_w divides W) the bins are uniform, non-overlapping blocks.
Tensor adaptive_avg_pool2d(const Tensor& x, int out_h, int out_w);

}  // namespace wm
