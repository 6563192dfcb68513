#pragma once
// Reductions along dims, with backward.
#include <vector>

#include "core/tensor.h"

namespace wm {

Tensor sum(const Tensor& x);  // all elements -> 0-d
Tensor mean(const Tensor& x);
Tensor sum(const Tensor& x, const std::vector<int>& dims, bool keepdim = false);
Tensor mean(const Tensor& x, const std::vector<int>& dims, bool keepdim = false);
// Maximum along one dim; the gradient goes to the first maximal element.
Tensor max(const Tensor& x, int dim, bool keepdim = false);
Tensor max(const Tensor& x);  // over all elements -> 0-d

}  // namespace wm
