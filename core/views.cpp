// View ops (reshape, permute, narrow, slice, select, unsqueeze/squeeze, expand) and their backward:
// each backward adds the incoming gradient into the matching view of the input's gradient buffer.
#include <numeric>
#include <stdexcept>

#include "core/autograd.h"
#include "core/strided.h"
#include "core/tensor.h"

namespace wm {

namespace {

// Backward of any view whose elements map one-to-one onto the input: apply the same view (same shape,
// strides, offset relative to the input) to the input's gradient buffer and accumulate into it.
struct StridedViewNode : Node {
  Shape shape, strides;
  int64_t offset;  // relative to a contiguous buffer with the input's shape
  const char* op;
  StridedViewNode(Shape sh, Shape st, int64_t off, const char* o)
      : shape(sh), strides(st), offset(off), op(o) {}
  const char* name() const override { return op; }
  void backward(const Tensor& g) override {
    if (!inputs[0].requires_grad()) return;
    TensorImpl* in = inputs[0].impl();
    if (!in->grad && offset == 0 && shape.numel() == in->shape.numel() &&
        strides == contiguous_strides(shape)) {
      // A view that keeps the contiguous element order (view/reshape/unsqueeze/squeeze) and an input
      // with no gradient yet: the output's gradient buffer becomes the input's, no copy. The engine
      // drops the output's reference right after this node runs.
      in->grad = make_view(g, in->shape, contiguous_strides(in->shape), g.offset()).impl_ptr();
      return;
    }
    if (!in->grad && shape.numel() == in->shape.numel()) {
      // A one-to-one view (permute, transpose): copy the gradient through it, no zero fill and add.
      Tensor gb = Tensor::empty(in->shape, in->dtype);
      NoGradGuard ng;
      make_view(gb, shape, strides, gb.offset() + offset).copy_(g);
      in->grad = gb.impl_ptr();
      return;
    }
    Tensor gb = grad_buffer(inputs[0]);
    accumulate_(make_view(gb, shape, strides, gb.offset() + offset), g);
  }
};

// The same view expressed on the contiguous layout of `in` (used by backward on the gradient buffer).
// Works because every view op below composes shape/stride maps linearly in the input's index space.
Tensor finish_view(const Tensor& in, const Shape& shape, const Shape& strides, int64_t offset,
                   const Shape& gshape, const Shape& gstrides, int64_t goffset, const char* op) {
  Tensor out = make_view(in, shape, strides, offset);
  record<StridedViewNode>(out, {in}, gshape, gstrides, goffset, op);
  return out;
}

}  // namespace

Tensor Tensor::view(const Shape& new_shape_in) const {
  Shape new_shape = new_shape_in;
  int infer = -1;
  int64_t known = 1;
  for (int i = 0; i < new_shape.size(); ++i) {
    if (new_shape[i] == -1) {
      if (infer >= 0) throw std::invalid_argument("view: more than one -1 in " + new_shape_in.str());
      infer = i;
    } else {
      known *= new_shape[i];
    }
  }
  if (infer >= 0) new_shape[infer] = known ? numel() / known : 0;
  if (new_shape.numel() != numel())
    throw std::invalid_argument("view: cannot view " + str() + " as " + new_shape_in.str());
  if (!is_contiguous())
    throw std::invalid_argument("view: tensor " + str() + " is not contiguous; use reshape");
  Shape st = contiguous_strides(new_shape);
  return finish_view(*this, new_shape, st, offset(), new_shape, st, 0, "view");
}

Tensor Tensor::reshape(const Shape& new_shape) const {
  if (is_contiguous()) return view(new_shape);
  return clone().view(new_shape);
}

Tensor Tensor::permute(const std::vector<int>& dims) const {
  if (int(dims.size()) != dim())
    throw std::invalid_argument("permute: " + std::to_string(dims.size()) + " dims for " + str());
  std::vector<bool> seen(dim(), false);
  Shape sh, st, gst;
  Shape cst = contiguous_strides(shape());
  for (int d : dims) {
    int n = normalize_dim(d, dim(), "permute");
    if (seen[n]) throw std::invalid_argument("permute: repeated dim in permutation for " + str());
    seen[n] = true;
    sh.push_back(shape()[n]);
    st.push_back(strides()[n]);
    gst.push_back(cst[n]);
  }
  return finish_view(*this, sh, st, offset(), sh, gst, 0, "permute");
}

Tensor Tensor::transpose(int a, int b) const {
  std::vector<int> p(dim());
  std::iota(p.begin(), p.end(), 0);
  std::swap(p[normalize_dim(a, dim(), "transpose")], p[normalize_dim(b, dim(), "transpose")]);
  return permute(p);
}

Tensor Tensor::slice(int d_in, int64_t start, int64_t end, int64_t step) const {
  int d = normalize_dim(d_in, dim(), "slice");
  int64_t n = shape()[d];
  if (step <= 0) throw std::invalid_argument("slice: step must be positive");
  if (start < 0) start += n;
  if (end < 0) end += n;
  start = std::clamp<int64_t>(start, 0, n);
  end = std::clamp<int64_t>(end, start, n);
  Shape sh = shape(), st = strides();
  Shape gst = contiguous_strides(shape());
  sh[d] = (end - start + step - 1) / step;
  st[d] *= step;
  int64_t goff = start * gst[d];
  gst[d] *= step;
  return finish_view(*this, sh, st, offset() + start * strides()[d], sh, gst, goff, "slice");
}

Tensor Tensor::narrow(int d_in, int64_t start, int64_t length) const {
  int d = normalize_dim(d_in, dim(), "narrow");
  if (start < 0 || length < 0 || start + length > shape()[d])
    throw std::invalid_argument("narrow: [" + std::to_string(start) + ", " + std::to_string(start + length) +
                                ") out of range for dim " + std::to_string(d) + " of " + str());
  return slice(d, start, start + length);
}

Tensor Tensor::select(int d_in, int64_t index) const {
  int d = normalize_dim(d_in, dim(), "select");
  int64_t n = shape()[d];
  if (index < 0) index += n;
  if (index < 0 || index >= n)
    throw std::invalid_argument("select: index " + std::to_string(index) + " out of range for dim " +
                                std::to_string(d) + " of " + str());
  Shape sh = shape(), st = strides(), gst = contiguous_strides(shape());
  int64_t goff = index * gst[d];
  int64_t off = offset() + index * st[d];
  sh.erase(d), st.erase(d), gst.erase(d);
  return finish_view(*this, sh, st, off, sh, gst, goff, "select");
}

Tensor Tensor::unsqueeze(int d_in) const {
  int d = normalize_dim(d_in, dim() + 1, "unsqueeze");
  Shape sh = shape(), st = strides(), gst = contiguous_strides(shape());
  int64_t inner = d < dim() ? st[d] * sh[d] : 1;
  sh.insert(d, 1), st.insert(d, inner), gst.insert(d, 1);
  return finish_view(*this, sh, st, offset(), sh, gst, 0, "unsqueeze");
}

Tensor Tensor::squeeze(int d_in) const {
  int d = normalize_dim(d_in, dim(), "squeeze");
  if (shape()[d] != 1)
    throw std::invalid_argument("squeeze: dim " + std::to_string(d) + " of " + str() + " is not 1");
  Shape sh = shape(), st = strides(), gst = contiguous_strides(shape());
  sh.erase(d), st.erase(d), gst.erase(d);
  return finish_view(*this, sh, st, offset(), sh, gst, 0, "squeeze");
}

Tensor Tensor::flatten(int start_in, int end_in) const {
  if (dim() == 0) return reshape(Shape{1});
  int s = normalize_dim(start_in, dim(), "flatten"), e = normalize_dim(end_in, dim(), "flatten");
  Shape sh;
  for (int i = 0; i < s; ++i) sh.push_back(shape()[i]);
  int64_t m = 1;
  for (int i = s; i <= e; ++i) m *= shape()[i];
  sh.push_back(m);
  for (int i = e + 1; i < dim(); ++i) sh.push_back(shape()[i]);
  return reshape(sh);
}

namespace {
struct ExpandNode : Node {
  const char* name() const override { return "expand"; }
  void backward(const Tensor& g) override {
    if (inputs[0].requires_grad()) accumulate_(grad_buffer(inputs[0]), g);
  }
};
}  // namespace

Tensor Tensor::expand(const Shape& target) const {
  Shape b = broadcast_shapes(shape(), target, "expand");
  if (b != target) throw std::invalid_argument("expand: cannot expand " + str() + " to " + target.str());
  Tensor out = make_view(*this, target, broadcast_strides(shape(), strides(), target), offset());
  record<ExpandNode>(out, {*this});
  return out;
}

}  // namespace wm
