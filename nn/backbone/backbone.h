#pragma once
// Frozen dense-descriptor backbones: a 448×448 RGB image → a 32×32 grid of D-dimensional descriptors, one per
// 14×14 patch, each L2-normalized. Inference only: implementations run the project's kernels without a tape
// and keep their scratch memory between calls, so one instance is not safe to share across threads.
#include <cstdint>
#include <memory>
#include <string>

namespace wm::nn {

inline constexpr int kBackboneInput = 448;                             // input side, px
inline constexpr int kBackbonePatch = 14;                              // patch side, px
inline constexpr int kBackboneGrid = kBackboneInput / kBackbonePatch;  // 32 patches per side

// An 8-bit RGB image, row-major, 3 interleaved channels per pixel, rows `row_stride` bytes apart.
struct RgbView {
  const uint8_t* data = nullptr;
  int width = 0, height = 0;
  int64_t row_stride = 0;
};

class Backbone {
 public:
  virtual ~Backbone() = default;
  // Descriptor length D.
  virtual int dim() const = 0;
  // Names the implementation and everything that changes its output (weights file digest, options), so a
  // feature file can say which backbone produced it and a runtime can refuse a mismatched one.
  virtual std::string identity() const = 0;
  // rgb must be kBackboneInput × kBackboneInput (throws std::invalid_argument naming the size otherwise)
  // unless accepts_any_size(). out (32,32,D) row-major: out[(gy·32 + gx)·D + d], patch (gy,gx) covering
  // rows gy·H/32 … (gy+1)·H/32 and columns gx·W/32 … (gx+1)·W/32 (14×14 px at 448×448).
  virtual void describe(const RgbView& rgb, float* out) = 0;
  // True when describe() samples a frame of any size directly. Descriptors that are meant to be rotation
  // invariant need this: resizing 640×480 to 448×448 squashes x and y differently, which turns an in-plane
  // rotation of the target into a rotation plus shear.
  virtual bool accepts_any_size() const { return false; }
};

}  // namespace wm::nn
