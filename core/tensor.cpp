#include "core/tensor.h"

#include <cmath>
#include <cstring>
#include <numeric>
#include <stdexcept>

#include "core/autograd.h"
#include "core/strided.h"

namespace wm {

namespace {

Tensor new_tensor(const Shape& shape, DType dtype) {
  for (int64_t d : shape)
    if (d < 0) throw std::invalid_argument("Tensor: negative dimension in shape " + shape.str());
  auto impl = std::make_shared<TensorImpl>();
  impl->storage = std::make_shared<Storage>(std::max<int64_t>(shape.numel(), 1) * dtype_size(dtype));
  impl->shape = shape;
  impl->strides = contiguous_strides(shape);
  impl->dtype = dtype;
  return Tensor(std::move(impl));
}

void check_writable(const Tensor& t, const char* op) {
  if (grad_enabled() && t.grad_fn())
    throw std::invalid_argument(std::string(op) + ": in-place write to a tensor that has autograd history");
}

}  // namespace

// ---------------------------------------------------------------------------------------------- factories

Tensor Tensor::empty(const Shape& shape, DType dtype) { return new_tensor(shape, dtype); }

Tensor Tensor::zeros(const Shape& shape, DType dtype) {
  Tensor t = new_tensor(shape, dtype);
  // Gradient buffers are zeroed on every backward; split large fills across threads.
  char* p = static_cast<char*>(t.raw_data());
  int64_t bytes = t.numel() * dtype_size(dtype);
  const int64_t chunk = 1 << 16;
  parallel_for((bytes + chunk - 1) / chunk, bytes / 4, [&](int64_t c0, int64_t c1) {
    int64_t b = c0 * chunk, e = std::min(bytes, c1 * chunk);
    std::memset(p + b, 0, e - b);
  });
  return t;
}

Tensor Tensor::full(const Shape& shape, double value, DType dtype) {
  Tensor t = new_tensor(shape, dtype);
  t.fill_(value);
  return t;
}

Tensor Tensor::ones(const Shape& shape, DType dtype) { return full(shape, 1.0, dtype); }
Tensor Tensor::scalar(double value, DType dtype) { return full(Shape{}, value, dtype); }

Tensor Tensor::from_vector(const std::vector<double>& values, const Shape& shape, DType dtype) {
  if (int64_t(values.size()) != shape.numel())
    throw std::invalid_argument("Tensor::from_vector: " + std::to_string(values.size()) +
                                " values for shape " + shape.str());
  Tensor t = new_tensor(shape, dtype);
  WM_DISPATCH(dtype, T, {
    T* p = t.data<T>();
    for (size_t i = 0; i < values.size(); ++i) p[i] = T(values[i]);
  });
  return t;
}

Tensor Tensor::from_floats(const std::vector<float>& values, const Shape& shape) {
  if (int64_t(values.size()) != shape.numel())
    throw std::invalid_argument("Tensor::from_floats: " + std::to_string(values.size()) +
                                " values for shape " + shape.str());
  Tensor t = new_tensor(shape, DType::F32);
  std::memcpy(t.data<float>(), values.data(), values.size() * sizeof(float));
  return t;
}

Tensor Tensor::arange(int64_t n, DType dtype) {
  Tensor t = new_tensor(Shape{n}, dtype);
  WM_DISPATCH(dtype, T, {
    T* p = t.data<T>();
    for (int64_t i = 0; i < n; ++i) p[i] = T(i);
  });
  return t;
}

Tensor Tensor::randn(const Shape& shape, Rng& rng, DType dtype, double stddev) {
  Tensor t = new_tensor(shape, dtype);
  WM_DISPATCH(dtype, T, {
    T* p = t.data<T>();
    for (int64_t i = 0; i < t.numel(); ++i) p[i] = T(rng.normal() * stddev);
  });
  return t;
}

Tensor Tensor::uniform(const Shape& shape, Rng& rng, double lo, double hi, DType dtype) {
  Tensor t = new_tensor(shape, dtype);
  WM_DISPATCH(dtype, T, {
    T* p = t.data<T>();
    for (int64_t i = 0; i < t.numel(); ++i) p[i] = T(rng.uniform(lo, hi));
  });
  return t;
}

// ---------------------------------------------------------------------------------------------- access

bool Tensor::is_contiguous() const {
  int64_t expected = 1;
  for (int i = dim() - 1; i >= 0; --i) {
    if (impl_->shape[i] == 1) continue;
    if (impl_->strides[i] != expected) return false;
    expected *= impl_->shape[i];
  }
  return true;
}

std::string Tensor::str() const {
  if (!impl_) return "undefined";
  return std::string(dtype_name(dtype())) + shape().str();
}

double Tensor::item() const {
  if (numel() != 1)
    throw std::invalid_argument("Tensor::item: tensor " + str() + " has more than one element");
  double v = 0;
  WM_DISPATCH(dtype(), T, v = double(*data<T>()));
  return v;
}

double Tensor::at(const std::vector<int64_t>& index) const {
  if (int(index.size()) != dim())
    throw std::invalid_argument("Tensor::at: " + std::to_string(index.size()) + " indices for " + str());
  int64_t off = 0;
  for (int i = 0; i < dim(); ++i) {
    if (index[i] < 0 || index[i] >= shape()[i])
      throw std::out_of_range("Tensor::at: index out of range for " + str());
    off += index[i] * strides()[i];
  }
  double v = 0;
  WM_DISPATCH(dtype(), T, v = double(data<T>()[off]));
  return v;
}

std::vector<double> Tensor::to_vector() const {
  std::vector<double> out(numel());
  size_t i = 0;
  WM_DISPATCH(dtype(), T, {
    const T* p = data<T>();
    strided_for_each<1>(shape(), {strides()}, false,
                        [&](const std::array<int64_t, 1>& o) { out[i++] = p[o[0]]; });
  });
  return out;
}

std::vector<float> Tensor::to_floats() const {
  std::vector<double> v = to_vector();
  return std::vector<float>(v.begin(), v.end());
}

// ---------------------------------------------------------------------------------------------- autograd

Tensor& Tensor::set_requires_grad(bool on) {
  if (!is_leaf()) throw std::invalid_argument("set_requires_grad: only leaf tensors can be marked");
  impl_->requires_grad = on;
  return *this;
}

void Tensor::set_grad(const Tensor& g) {
  if (g.defined() && g.shape() != shape())
    throw std::invalid_argument("set_grad: gradient " + g.str() + " does not match tensor " + str());
  impl_->grad = g.impl_ptr();
}

void Tensor::backward(const Tensor& grad, bool retain_graph) const {
  run_backward(*this, grad, retain_graph);
}

Tensor Tensor::detach() const { return make_view(*this, shape(), strides(), offset()); }

Tensor make_view(const Tensor& base, const Shape& shape, const Shape& strides, int64_t offset) {
  auto impl = std::make_shared<TensorImpl>();
  impl->storage = base.impl()->storage;
  impl->offset = offset;
  impl->shape = shape;
  impl->strides = strides;
  impl->dtype = base.dtype();
  return Tensor(std::move(impl));
}

// ---------------------------------------------------------------------------------------------- copies

void accumulate_(const Tensor& dst, const Tensor& src) {
  check_same_dtype(dst, src, "accumulate");
  Shape b = broadcast_shapes(dst.shape(), src.shape(), "accumulate");
  if (b != src.shape())
    throw std::invalid_argument("accumulate: " + dst.shape().str() + " does not broadcast to " +
                                src.shape().str());
  Shape dst_st = broadcast_strides(dst.shape(), dst.strides(), src.shape());
  bool reduces = false;
  for (int i = 0; i < dst_st.size(); ++i) reduces |= dst_st[i] == 0 && src.shape()[i] > 1;
  WM_DISPATCH(dst.dtype(), T, {
    T* d = dst.data<T>();
    const T* s = src.data<T>();
    if (!reduces && dst.is_contiguous() && src.is_contiguous()) {
      int64_t n = src.numel();
      parallel_for(n, n, [&](int64_t b0, int64_t b1) {
        for (int64_t i = b0; i < b1; ++i) d[i] += s[i];
      });
    } else if (!reduces && src.dim() > 0 && dst_st[src.dim() - 1] == 1 && src.strides()[src.dim() - 1] == 1) {
      // Views whose rows are contiguous (permutes and slices of the leading dims): vectorized rows.
      strided_for_each_row<2>(src.shape(), {dst_st, src.strides()}, true,
                              [&](const std::array<int64_t, 2>& o, int64_t n) {
                                T* dr = d + o[0];
                                const T* sr = s + o[1];
                                WM_SIMD
                                for (int64_t i = 0; i < n; ++i) dr[i] += sr[i];
                              });
    } else {
      strided_for_each<2>(src.shape(), {dst_st, src.strides()}, !reduces,
                          [&](const std::array<int64_t, 2>& o) { d[o[0]] += s[o[1]]; });
    }
  });
}

Tensor& Tensor::fill_(double value) {
  check_writable(*this, "fill_");
  WM_DISPATCH(dtype(), T, {
    T* p = data<T>();
    T v = T(value);
    if (is_contiguous())
      std::fill(p, p + numel(), v);
    else
      strided_for_each<1>(shape(), {strides()}, false, [&](const std::array<int64_t, 1>& o) { p[o[0]] = v; });
  });
  return *this;
}

Tensor& Tensor::copy_(const Tensor& src) {
  check_writable(*this, "copy_");
  if (src.shape() != shape())
    throw std::invalid_argument("copy_: source " + src.str() + " does not match destination " + str());
  WM_DISPATCH(dtype(), D, {
    D* d = data<D>();
    WM_DISPATCH(src.dtype(), S, {
      const S* s = src.data<S>();
      if (is_contiguous() && src.is_contiguous()) {
        int64_t n = numel();
        parallel_for(n, n, [&](int64_t b, int64_t e) {
          for (int64_t i = b; i < e; ++i) d[i] = D(s[i]);
        });
      } else if (dim() > 0 && strides()[dim() - 1] == 1 && src.strides()[dim() - 1] == 1) {
        strided_for_each_row<2>(shape(), {strides(), src.strides()}, true,
                                [&](const std::array<int64_t, 2>& o, int64_t n) {
                                  D* dr = d + o[0];
                                  const S* sr = s + o[1];
                                  WM_SIMD
                                  for (int64_t i = 0; i < n; ++i) dr[i] = D(sr[i]);
                                });
      } else {
        strided_for_each<2>(shape(), {strides(), src.strides()}, true,
                            [&](const std::array<int64_t, 2>& o) { d[o[0]] = D(s[o[1]]); });
      }
    });
  });
  return *this;
}

namespace {

struct CopyNode : Node {
  const char* name() const override { return "contiguous"; }
  void backward(const Tensor& g) override {
    if (inputs[0].requires_grad()) accumulate_(grad_buffer(inputs[0]), g);
  }
};

struct CastNode : Node {
  const char* name() const override { return "to"; }
  void backward(const Tensor& g) override {
    const Tensor& in = inputs[0];
    if (!in.requires_grad()) return;
    Tensor cast = Tensor::empty(g.shape(), in.dtype());
    cast.copy_(g);
    accumulate_(grad_buffer(in), cast);
  }
};

}  // namespace

Tensor Tensor::clone() const {
  Tensor out = Tensor::empty(shape(), dtype());
  {
    NoGradGuard ng;
    out.copy_(*this);
  }
  record<CopyNode>(out, {*this});
  return out;
}

Tensor Tensor::contiguous() const { return is_contiguous() ? *this : clone(); }

Tensor Tensor::to(DType dt) const {
  if (dt == dtype()) return *this;
  Tensor out = Tensor::empty(shape(), dt);
  {
    NoGradGuard ng;
    out.copy_(*this);
  }
  record<CastNode>(out, {*this});
  return out;
}

void check_same_dtype(const Tensor& a, const Tensor& b, const char* op) {
  if (a.dtype() != b.dtype())
    throw std::invalid_argument(std::string(op) + ": dtypes differ: " + a.str() + " vs " + b.str());
}

void check_dim(const Tensor& t, int d, const char* op) {
  if (t.dim() != d)
    throw std::invalid_argument(std::string(op) + ": expected a " + std::to_string(d) + "-d tensor, got " +
                                t.str());
}

}  // namespace wm
