#pragma once
// Ops that assemble or pick elements: concat, stack, index_select, gather.
#include <vector>

#include "core/tensor.h"

namespace wm {

// Integer indices with a shape (the engine's tensors are floating point only).
struct Index {
  Shape shape;
  std::vector<int64_t> values;
  Index() = default;
  Index(std::vector<int64_t> v) : shape{int64_t(v.size())}, values(std::move(v)) {}
  Index(Shape s, std::vector<int64_t> v) : shape(s), values(std::move(v)) {}
};

Tensor concat(const std::vector<Tensor>& xs, int dim);
Tensor stack(const std::vector<Tensor>& xs, int dim);
// x (..., n, ...) -> (..., len(index), ...): rows of `dim` picked by a 1-d index; repeats accumulate.
Tensor index_select(const Tensor& x, int dim, const Index& index);
// out[i][j][k] = x[index[i][j][k]][j][k] for dim 0 (NumPy take_along_axis); index has x's rank, and
// its extents may be smaller than x's off `dim`.
Tensor gather(const Tensor& x, int dim, const Index& index);

}  // namespace wm
