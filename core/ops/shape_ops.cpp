#include "core/ops/shape_ops.h"

#include "core/autograd.h"
#include "core/strided.h"

namespace wm {

namespace {

// Copies src into the view of dst starting at `start` along dim (or the reverse, for backward).
struct ConcatNode : Node {
  int dim;
  std::vector<int64_t> starts;
  explicit ConcatNode(int d) : dim(d) {}
  const char* name() const override { return "concat"; }
  void backward(const Tensor& g) override {
    for (size_t i = 0; i < inputs.size(); ++i) {
      if (!inputs[i].requires_grad()) continue;
      NoGradGuard ng;
      accumulate_(grad_buffer(inputs[i]), g.narrow(dim, starts[i], inputs[i].shape()[dim]));
    }
  }
};

}  // namespace

Tensor concat(const std::vector<Tensor>& xs, int dim_in) {
  if (xs.empty()) throw std::invalid_argument("concat: no tensors");
  const Tensor& first = xs[0];
  int dim = normalize_dim(dim_in, first.dim(), "concat");
  Shape out_shape = first.shape();
  out_shape[dim] = 0;
  for (size_t i = 0; i < xs.size(); ++i) {
    const Tensor& x = xs[i];
    check_same_dtype(first, x, "concat");
    bool ok = x.dim() == first.dim();
    for (int d = 0; ok && d < x.dim(); ++d) ok = d == dim || x.shape()[d] == first.shape()[d];
    if (!ok)
      throw std::invalid_argument("concat: tensor " + std::to_string(i) + " has shape " + x.shape().str() +
                                  ", incompatible with " + first.shape().str() + " along dim " +
                                  std::to_string(dim));
    out_shape[dim] += x.shape()[dim];
  }
  Tensor out = Tensor::empty(out_shape, first.dtype());
  std::vector<int64_t> starts;
  {
    NoGradGuard ng;
    int64_t at = 0;
    for (const Tensor& x : xs) {
      starts.push_back(at);
      out.narrow(dim, at, x.shape()[dim]).copy_(x);
      at += x.shape()[dim];
    }
  }
  if (auto* node = record<ConcatNode>(out, xs, dim)) node->starts = std::move(starts);
  return out;
}

Tensor stack(const std::vector<Tensor>& xs, int dim_in) {
  if (xs.empty()) throw std::invalid_argument("stack: no tensors");
  int dim = normalize_dim(dim_in, xs[0].dim() + 1, "stack");
  std::vector<Tensor> us;
  us.reserve(xs.size());
  for (size_t i = 0; i < xs.size(); ++i) {
    if (xs[i].shape() != xs[0].shape())
      throw std::invalid_argument("stack: tensor " + std::to_string(i) + " has shape " + xs[i].shape().str() +
                                  ", expected " + xs[0].shape().str());
    us.push_back(xs[i].unsqueeze(dim));
  }
  return concat(us, dim);
}

namespace {

void check_indices(const Index& index, int64_t n, const char* op) {
  if (int64_t(index.values.size()) != index.shape.numel())
    throw std::invalid_argument(std::string(op) + ": index has " + std::to_string(index.values.size()) +
                                " values for shape " + index.shape.str());
  for (int64_t v : index.values)
    if (v < 0 || v >= n)
      throw std::invalid_argument(std::string(op) + ": index " + std::to_string(v) + " out of range [0, " +
                                  std::to_string(n) + ")");
}

struct IndexSelectNode : Node {
  int dim;
  std::vector<int64_t> index;
  IndexSelectNode(int d, std::vector<int64_t> i) : dim(d), index(std::move(i)) {}
  const char* name() const override { return "index_select"; }
  void backward(const Tensor& g) override {
    if (!inputs[0].requires_grad()) return;
    NoGradGuard ng;
    Tensor gb = grad_buffer(inputs[0]);
    // Sequential over the index so repeated entries accumulate deterministically.
    for (size_t i = 0; i < index.size(); ++i)
      accumulate_(gb.select(dim, index[i]), g.select(dim, int64_t(i)));
  }
};

}  // namespace

Tensor index_select(const Tensor& x, int dim_in, const Index& index) {
  int dim = normalize_dim(dim_in, x.dim(), "index_select");
  if (index.shape.size() != 1)
    throw std::invalid_argument("index_select: index must be 1-d, got shape " + index.shape.str());
  check_indices(index, x.shape()[dim], "index_select");
  Shape out_shape = x.shape();
  out_shape[dim] = int64_t(index.values.size());
  Tensor out = Tensor::empty(out_shape, x.dtype());
  {
    NoGradGuard ng;
    for (size_t i = 0; i < index.values.size(); ++i)
      out.select(dim, int64_t(i)).copy_(x.select(dim, index.values[i]));
  }
  record<IndexSelectNode>(out, {x}, dim, index.values);
  return out;
}

namespace {

struct GatherNode : Node {
  int dim;
  Index index;
  GatherNode(int d, Index i) : dim(d), index(std::move(i)) {}
  const char* name() const override { return "gather"; }
  void backward(const Tensor& g) override {
    if (!inputs[0].requires_grad()) return;
    Tensor gb = grad_buffer(inputs[0]);
    Shape ist = contiguous_strides(index.shape);
    Shape xst = gb.strides();
    Shape xst_nodim = xst;
    xst_nodim[dim] = 0;
    WM_DISPATCH(g.dtype(), T, {
      T* dp = gb.data<T>();
      const T* gp = g.data<T>();
      strided_for_each<3>(
          index.shape, {xst_nodim, ist, g.strides()}, false,
          [&](const std::array<int64_t, 3>& o) { dp[o[0] + index.values[o[1]] * xst[dim]] += gp[o[2]]; });
    });
  }
};

}  // namespace

Tensor gather(const Tensor& x, int dim_in, const Index& index) {
  int dim = normalize_dim(dim_in, x.dim(), "gather");
  if (index.shape.size() != x.dim())
    throw std::invalid_argument("gather: index shape " + index.shape.str() + " must have the rank of " +
                                x.str());
  for (int d = 0; d < x.dim(); ++d)
    if (d != dim && index.shape[d] > x.shape()[d])
      throw std::invalid_argument("gather: index shape " + index.shape.str() + " exceeds " + x.shape().str() +
                                  " off dim " + std::to_string(dim));
  check_indices(index, x.shape()[dim], "gather");
  Tensor out = Tensor::empty(index.shape, x.dtype());
  Shape ist = contiguous_strides(index.shape);
  Shape xst = x.strides();
  xst[dim] = 0;
  WM_DISPATCH(x.dtype(), T, {
    const T* xp = x.data<T>();
    T* op = out.data<T>();
    int64_t sd = x.strides()[dim];
    strided_for_each<3>(index.shape, {xst, ist, out.strides()}, true, [&](const std::array<int64_t, 3>& o) {
      op[o[2]] = xp[o[0] + index.values[o[1]] * sd];
    });
  });
  record<GatherNode>(out, {x}, dim, index);
  return out;
}

}  // namespace wm
