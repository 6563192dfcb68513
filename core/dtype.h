#pragma once
// Element types the engine computes in: float32 for training and inference, float64 for gradient checks.
#include <cstddef>
#include <cstdint>
#include <stdexcept>
#include <string>

namespace wm {

enum class DType : uint8_t { F32, F64 };

inline size_t dtype_size(DType d) { return d == DType::F32 ? 4 : 8; }
inline const char* dtype_name(DType d) { return d == DType::F32 ? "float32" : "float64"; }

template <class T>
constexpr DType dtype_of();
template <>
constexpr DType dtype_of<float>() {
  return DType::F32;
}
template <>
constexpr DType dtype_of<double>() {
  return DType::F64;
}

}  // namespace wm

// Runs the statement with `T` bound to the C++ type of dtype `dt`.
#define WM_DISPATCH(dt, T, ...) \
  do {                          \
    switch (dt) {               \
      case ::wm::DType::F32: {  \
        using T = float;        \
        __VA_ARGS__;            \
        break;                  \
      }                         \
      case ::wm::DType::F64: {  \
        using T = double;       \
        __VA_ARGS__;            \
        break;                  \
      }                         \
    }                           \
  } while (0)
