#pragma once
// Tensor: a strided view of shared storage, in float32 or float64, with optional autograd history.
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "core/dtype.h"
#include "core/memory.h"
#include "core/rng.h"
#include "core/shape.h"

namespace wm {

class Node;

struct TensorImpl {
  std::shared_ptr<Storage> storage;
  int64_t offset = 0;  // in elements
  Shape shape, strides;
  DType dtype = DType::F32;
  bool requires_grad = false;  // set on leaves that collect gradients
  std::shared_ptr<TensorImpl> grad;
  std::shared_ptr<Node> grad_fn;  // the op that produced this tensor; null for leaves
};

class Tensor {
 public:
  Tensor() = default;
  explicit Tensor(std::shared_ptr<TensorImpl> impl) : impl_(std::move(impl)) {}

  // Factories. Storage comes from the caching allocator.
  static Tensor empty(const Shape& shape, DType dtype = DType::F32);
  static Tensor zeros(const Shape& shape, DType dtype = DType::F32);
  static Tensor ones(const Shape& shape, DType dtype = DType::F32);
  static Tensor full(const Shape& shape, double value, DType dtype = DType::F32);
  static Tensor scalar(double value, DType dtype = DType::F32);
  static Tensor from_vector(const std::vector<double>& values, const Shape& shape, DType dtype = DType::F32);
  static Tensor from_floats(const std::vector<float>& values, const Shape& shape);
  static Tensor arange(int64_t n, DType dtype = DType::F32);
  static Tensor randn(const Shape& shape, Rng& rng, DType dtype = DType::F32, double stddev = 1.0);
  static Tensor uniform(const Shape& shape, Rng& rng, double lo, double hi, DType dtype = DType::F32);

  bool defined() const { return impl_ != nullptr; }
  const Shape& shape() const { return impl_->shape; }
  const Shape& strides() const { return impl_->strides; }
  int dim() const { return impl_->shape.size(); }
  int64_t size(int d) const { return impl_->shape[normalize_dim(d, dim(), "size")]; }
  int64_t numel() const { return impl_->shape.numel(); }
  int64_t offset() const { return impl_->offset; }
  DType dtype() const { return impl_->dtype; }
  bool is_contiguous() const;
  std::string str() const;  // "float32(2,3)"

  // Pointer to the first element; checks the element type.
  template <class T>
  T* data() const {
    if (dtype_of<T>() != impl_->dtype)
      throw std::invalid_argument(std::string("Tensor::data: tensor is ") + dtype_name(impl_->dtype) +
                                  ", asked for " + dtype_name(dtype_of<T>()));
    return static_cast<T*>(impl_->storage->data()) + impl_->offset;
  }
  void* raw_data() const {
    return static_cast<char*>(impl_->storage->data()) + impl_->offset * dtype_size(impl_->dtype);
  }
  double item() const;  // value of a one-element tensor
  double at(const std::vector<int64_t>& index) const;
  std::vector<double> to_vector() const;  // all values in logical (row-major) order
  std::vector<float> to_floats() const;

  // Autograd.
  bool requires_grad() const { return impl_->requires_grad || impl_->grad_fn != nullptr; }
  Tensor& set_requires_grad(bool on = true);
  bool is_leaf() const { return impl_->grad_fn == nullptr; }
  Tensor grad() const { return Tensor(impl_->grad); }
  void set_grad(const Tensor& g);
  void clear_grad() { impl_->grad.reset(); }
  const std::shared_ptr<Node>& grad_fn() const { return impl_->grad_fn; }
  // Reverse-mode sweep from this tensor; `grad` defaults to ones for a one-element tensor.
  void backward(const Tensor& grad = Tensor(), bool retain_graph = false) const;
  Tensor detach() const;  // same storage, no history

  // Views: share storage; all are differentiable.
  Tensor view(const Shape& shape) const;     // requires compatible strides (throws otherwise)
  Tensor reshape(const Shape& shape) const;  // view when possible, copy otherwise; one -1 allowed
  Tensor permute(const std::vector<int>& dims) const;
  Tensor transpose(int a, int b) const;
  Tensor narrow(int dim, int64_t start, int64_t length) const;
  Tensor slice(int dim, int64_t start, int64_t end, int64_t step = 1) const;
  Tensor select(int dim, int64_t index) const;  // drops `dim`
  Tensor unsqueeze(int dim) const;
  Tensor squeeze(int dim) const;
  Tensor flatten(int start_dim = 0, int end_dim = -1) const;
  Tensor expand(const Shape& shape) const;  // broadcast view (stride 0 on expanded dims)

  Tensor contiguous() const;     // itself when already contiguous, else a differentiable copy
  Tensor clone() const;          // always a differentiable copy
  Tensor to(DType dtype) const;  // differentiable cast

  // In-place data writes. They record no history and refuse tensors that are part of a graph.
  Tensor& fill_(double value);
  Tensor& zero_() { return fill_(0.0); }
  Tensor& copy_(const Tensor& src);  // same shape, any layouts, any dtypes

  TensorImpl* impl() const { return impl_.get(); }
  const std::shared_ptr<TensorImpl>& impl_ptr() const { return impl_; }
  bool same(const Tensor& o) const { return impl_ == o.impl_; }

 private:
  std::shared_ptr<TensorImpl> impl_;
};

// A view with explicit shape/strides/offset on `base`'s storage; records no history.
Tensor make_view(const Tensor& base, const Shape& shape, const Shape& strides, int64_t offset);

// dst += src summed down to dst's shape (dst's shape must broadcast to src's). Any layouts. No history.
void accumulate_(const Tensor& dst, const Tensor& src);

// Throws "op: expected dtype X, got Y" unless both tensors share a dtype.
void check_same_dtype(const Tensor& a, const Tensor& b, const char* op);
// Throws "op: expected a d-dimensional tensor, got shape (…)".
void check_dim(const Tensor& t, int d, const char* op);

}  // namespace wm
