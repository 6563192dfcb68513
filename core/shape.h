#pragma once
// Fixed-capacity dimension list: shapes and strides never touch the heap.
#include <algorithm>
#include <cassert>
#include <cstdint>
#include <initializer_list>
#include <stdexcept>
#include <string>
#include <vector>

namespace wm {

constexpr int kMaxDims = 8;

class Shape {
 public:
  Shape() = default;
  Shape(std::initializer_list<int64_t> dims) {
    if (dims.size() > kMaxDims) throw std::invalid_argument("Shape: more than 8 dimensions");
    for (int64_t d : dims) d_[n_++] = d;
  }
  explicit Shape(const std::vector<int64_t>& dims) {
    if (dims.size() > kMaxDims) throw std::invalid_argument("Shape: more than 8 dimensions");
    for (int64_t d : dims) d_[n_++] = d;
  }
  static Shape filled(int n, int64_t v) {
    Shape s;
    for (int i = 0; i < n; ++i) s.push_back(v);
    return s;
  }

  int size() const { return n_; }
  bool empty() const { return n_ == 0; }
  int64_t operator[](int i) const { return d_[i]; }
  int64_t& operator[](int i) { return d_[i]; }
  // Negative indices count from the back, as in NumPy.
  int64_t at(int i) const { return d_[i < 0 ? i + n_ : i]; }
  const int64_t* begin() const { return d_; }
  const int64_t* end() const { return d_ + n_; }
  int64_t* begin() { return d_; }
  int64_t* end() { return d_ + n_; }
  int64_t back() const { return d_[n_ - 1]; }

  void push_back(int64_t v) {
    if (n_ == kMaxDims) throw std::invalid_argument("Shape: more than 8 dimensions");
    d_[n_++] = v;
  }
  void insert(int pos, int64_t v) {
    if (n_ == kMaxDims) throw std::invalid_argument("Shape: more than 8 dimensions");
    for (int i = n_; i > pos; --i) d_[i] = d_[i - 1];
    d_[pos] = v;
    ++n_;
  }
  void erase(int pos) {
    for (int i = pos; i + 1 < n_; ++i) d_[i] = d_[i + 1];
    --n_;
  }

  int64_t numel() const {
    int64_t n = 1;
    for (int i = 0; i < n_; ++i) n *= d_[i];
    return n;
  }
  std::vector<int64_t> vec() const { return std::vector<int64_t>(d_, d_ + n_); }

  bool operator==(const Shape& o) const { return n_ == o.n_ && std::equal(d_, d_ + n_, o.d_); }
  bool operator!=(const Shape& o) const { return !(*this == o); }

  std::string str() const {
    std::string s = "(";
    for (int i = 0; i < n_; ++i) {
      if (i) s += ",";
      s += std::to_string(d_[i]);
    }
    if (n_ == 1) s += ",";
    return s + ")";
  }

 private:
  int64_t d_[kMaxDims] = {};
  int n_ = 0;
};

// Row-major (C-order) strides for a shape.
inline Shape contiguous_strides(const Shape& shape) {
  Shape st = Shape::filled(shape.size(), 1);
  for (int i = shape.size() - 2; i >= 0; --i) st[i] = st[i + 1] * std::max<int64_t>(shape[i + 1], 1);
  return st;
}

// Normalizes a possibly negative dimension index, throwing with the op name on overflow.
inline int normalize_dim(int dim, int ndim, const char* op) {
  int d = dim < 0 ? dim + ndim : dim;
  if (d < 0 || d >= ndim)
    throw std::invalid_argument(std::string(op) + ": dim " + std::to_string(dim) + " out of range for " +
                                std::to_string(ndim) + "-d tensor");
  return d;
}

// NumPy broadcasting of two shapes; throws naming the op and both shapes when they are incompatible.
inline Shape broadcast_shapes(const Shape& a, const Shape& b, const char* op) {
  int n = std::max(a.size(), b.size());
  Shape out = Shape::filled(n, 1);
  for (int i = 0; i < n; ++i) {
    int ia = a.size() - n + i, ib = b.size() - n + i;
    int64_t da = ia >= 0 ? a[ia] : 1, db = ib >= 0 ? b[ib] : 1;
    if (da != db && da != 1 && db != 1)
      throw std::invalid_argument(std::string(op) + ": shapes " + a.str() + " and " + b.str() +
                                  " cannot be broadcast");
    out[i] = da == 1 ? db : da;
  }
  return out;
}

}  // namespace wm
