#pragma once
// Generic loops over strided operands: the fallback path for views and broadcasting.
#include <array>
#include <cstdint>

#include "core/parallel.h"
#include "core/shape.h"

namespace wm {

// Calls f(offsets) for every index of `shape` in row-major order, where offsets[k] is the element
// offset of operand k (the dot product of the index with strides[k]). With `parallel`, rows are split
// across threads, so f must not write to locations another index also writes.
template <size_t N, class F>
void strided_for_each(const Shape& shape, const std::array<Shape, N>& strides, bool parallel, F&& f) {
  const int nd = shape.size();
  const int64_t numel = shape.numel();
  if (numel == 0) return;
  if (nd == 0) {
    std::array<int64_t, N> off{};
    f(off);
    return;
  }
  const int64_t inner = shape[nd - 1];
  const int64_t rows = numel / inner;
  std::array<int64_t, N> inner_stride;
  for (size_t k = 0; k < N; ++k) inner_stride[k] = strides[k][nd - 1];
  auto run_rows = [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      std::array<int64_t, N> off{};
      int64_t rem = r;
      for (int d = nd - 2; d >= 0; --d) {
        int64_t i = rem % shape[d];
        rem /= shape[d];
        for (size_t k = 0; k < N; ++k) off[k] += i * strides[k][d];
      }
      for (int64_t i = 0; i < inner; ++i) {
        f(off);
        for (size_t k = 0; k < N; ++k) off[k] += inner_stride[k];
      }
    }
  };
  if (parallel)
    parallel_for(rows, numel, run_rows);
  else
    run_rows(0, rows);
}

// Calls f(offsets, n) for every row of `shape` (all dims but the last): offsets[k] is where operand k's row
// starts and n the row length; operand k's elements along the row step by strides[k][last]. Lets callers
// vectorize rows whose last stride is 1. Parallel splits rows across threads.
template <size_t N, class F>
void strided_for_each_row(const Shape& shape, const std::array<Shape, N>& strides, bool parallel, F&& f) {
  const int nd = shape.size();
  const int64_t numel = shape.numel();
  if (numel == 0) return;
  if (nd == 0) {
    std::array<int64_t, N> off{};
    f(off, int64_t(1));
    return;
  }
  const int64_t inner = shape[nd - 1];
  const int64_t rows = numel / inner;
  auto run_rows = [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      std::array<int64_t, N> off{};
      int64_t rem = r;
      for (int d = nd - 2; d >= 0; --d) {
        int64_t i = rem % shape[d];
        rem /= shape[d];
        for (size_t k = 0; k < N; ++k) off[k] += i * strides[k][d];
      }
      f(off, inner);
    }
  };
  if (parallel)
    parallel_for(rows, numel, run_rows);
  else
    run_rows(0, rows);
}

// Strides of `from` (a shape broadcastable to `to`) laid over `to`: 0 on broadcast and missing dims.
inline Shape broadcast_strides(const Shape& from, const Shape& from_strides, const Shape& to) {
  Shape st = Shape::filled(to.size(), 0);
  int lead = to.size() - from.size();
  for (int i = 0; i < from.size(); ++i)
    st[lead + i] = from[i] == 1 && to[lead + i] != 1 ? 0 : from_strides[i];
  return st;
}

}  // namespace wm
