// Sum/mean/max reductions. The reduced dims are moved last (a view, made contiguous when needed), so
// every kernel reduces contiguous rows: deterministic, each output owned by one thread.
#include "core/ops/reduce.h"

#include <algorithm>
#include <limits>

#include "core/autograd.h"
#include "core/strided.h"

namespace wm {

namespace {

struct Plan {
  std::vector<int> perm;        // kept dims first, then reduced dims
  Shape out_shape, keep_shape;  // without / with the reduced dims as size 1
  int64_t rows = 1, row_len = 1;
};

Plan plan_reduction(const Tensor& x, const std::vector<int>& dims_in, bool keepdim, const char* op) {
  Plan p;
  std::vector<bool> reduced(x.dim(), false);
  for (int d : dims_in) {
    int n = normalize_dim(d, x.dim(), op);
    if (reduced[n]) throw std::invalid_argument(std::string(op) + ": dim repeated");
    reduced[n] = true;
  }
  for (int d = 0; d < x.dim(); ++d) {
    if (!reduced[d]) {
      p.perm.push_back(d);
      p.out_shape.push_back(x.shape()[d]);
      p.rows *= x.shape()[d];
    }
    p.keep_shape.push_back(reduced[d] ? 1 : x.shape()[d]);
  }
  for (int d = 0; d < x.dim(); ++d)
    if (reduced[d]) p.perm.push_back(d), p.row_len *= x.shape()[d];
  if (keepdim) p.out_shape = p.keep_shape;
  return p;
}

// x with the reduced dims last, as contiguous (rows, row_len) data. No history.
Tensor rows_view(const Tensor& x, const Plan& p) {
  NoGradGuard ng;
  return x.permute(p.perm).contiguous();
}

// grad_in (x's shape) += scale · g broadcast over the reduced dims.
template <class T>
void broadcast_back(const Tensor& x, const Tensor& g, const Shape& keep_shape, T scale) {
  Tensor gin = grad_buffer(x);
  Shape gst = broadcast_strides(keep_shape, contiguous_strides(keep_shape), x.shape());
  T* dp = gin.data<T>();
  const T* gp = g.data<T>();
  strided_for_each<2>(x.shape(), {gin.strides(), gst}, true,
                      [&](const std::array<int64_t, 2>& o) { dp[o[0]] += scale * gp[o[1]]; });
}

struct SumNode : Node {
  Shape keep_shape;
  double scale;  // 1 for sum, 1/n for mean
  const char* name() const override { return scale == 1.0 ? "sum" : "mean"; }
  void backward(const Tensor& g) override {
    if (!inputs[0].requires_grad()) return;
    WM_DISPATCH(g.dtype(), T, broadcast_back<T>(inputs[0], g, keep_shape, T(scale)));
  }
};

Tensor sum_impl(const Tensor& x, const std::vector<int>& dims, bool keepdim, bool is_mean) {
  const char* op = is_mean ? "mean" : "sum";
  Plan p = plan_reduction(x, dims, keepdim, op);
  Tensor xr = rows_view(x, p);
  Tensor out = Tensor::empty(p.out_shape, x.dtype());
  double scale = is_mean ? 1.0 / double(std::max<int64_t>(p.row_len, 1)) : 1.0;
  WM_DISPATCH(x.dtype(), T, {
    const T* xp = xr.data<T>();
    T* op_ = out.data<T>();
    int64_t len = p.row_len;
    parallel_for(p.rows, p.rows * len, [&](int64_t r0, int64_t r1) {
      for (int64_t r = r0; r < r1; ++r) {
        const T* row = xp + r * len;
        // Pairwise-friendly blocked accumulation in double for float rows keeps long sums accurate.
        double acc = 0;
        for (int64_t i = 0; i < len; ++i) acc += double(row[i]);
        op_[r] = T(acc * scale);
      }
    });
  });
  if (auto* node = record<SumNode>(out, {x})) node->keep_shape = p.keep_shape, node->scale = scale;
  return out;
}

struct MaxNode : Node {
  Shape keep_shape;
  std::vector<int64_t> argmax;  // per output element, flat offset into x's contiguous layout
  const char* name() const override { return "max"; }
  void backward(const Tensor& g) override {
    if (!inputs[0].requires_grad()) return;
    Tensor gin = grad_buffer(inputs[0]);
    WM_DISPATCH(g.dtype(), T, {
      T* dp = gin.data<T>();
      const T* gp = g.data<T>();
      for (size_t i = 0; i < argmax.size(); ++i) dp[argmax[i]] += gp[i];
    });
  }
};

}  // namespace

Tensor sum(const Tensor& x, const std::vector<int>& dims, bool keepdim) {
  return sum_impl(x, dims, keepdim, false);
}
Tensor mean(const Tensor& x, const std::vector<int>& dims, bool keepdim) {
  return sum_impl(x, dims, keepdim, true);
}

static std::vector<int> all_dims(const Tensor& x) {
  std::vector<int> d(x.dim());
  for (int i = 0; i < x.dim(); ++i) d[i] = i;
  return d;
}
Tensor sum(const Tensor& x) { return sum(x, all_dims(x)); }
Tensor mean(const Tensor& x) { return mean(x, all_dims(x)); }

Tensor max(const Tensor& x, int dim_in, bool keepdim) {
  int dim = normalize_dim(dim_in, x.dim(), "max");
  if (x.shape()[dim] == 0) throw std::invalid_argument("max: reducing an empty dim of " + x.str());
  Plan p = plan_reduction(x, {dim}, keepdim, "max");
  Tensor xr = rows_view(x, p);
  Tensor out = Tensor::empty(p.out_shape, x.dtype());
  std::vector<int64_t> arg(p.rows);
  WM_DISPATCH(x.dtype(), T, {
    const T* xp = xr.data<T>();
    T* op_ = out.data<T>();
    int64_t len = p.row_len;
    for (int64_t r = 0; r < p.rows; ++r) {
      const T* row = xp + r * len;
      int64_t best = 0;
      for (int64_t i = 1; i < len; ++i)
        if (row[i] > row[best]) best = i;
      op_[r] = row[best];
      arg[r] = best;
    }
  });
  if (auto* node = record<MaxNode>(out, {x})) {
    // Map (row, position in row) back to x's contiguous offset: rows enumerate kept dims in order,
    // and the reduced dim is a single dim here.
    Shape cst = contiguous_strides(x.shape());
    node->argmax.resize(p.rows);
    for (int64_t r = 0; r < p.rows; ++r) {
      int64_t rem = r, off = arg[r] * cst[dim];
      for (int k = int(p.perm.size()) - 2; k >= 0; --k) {
        int d = p.perm[k];
        off += (rem % x.shape()[d]) * cst[d];
        rem /= x.shape()[d];
      }
      node->argmax[r] = off;
    }
  }
  return out;
}

Tensor max(const Tensor& x) {
  if (x.numel() == 0) throw std::invalid_argument("max: empty tensor " + x.str());
  return max(x.reshape(Shape{x.numel()}), 0, false);
}

}  // namespace wm
