// Elementwise ops: forward and backward side by side. Contiguous same-shape operands take a flat,
// vectorized, parallel loop; views and broadcasting fall back to strided loops.
#include "core/ops/elementwise.h"

#include <cmath>
#include <type_traits>

#include "core/autograd.h"
#include "core/simd_math.h"
#include "core/strided.h"

namespace wm {

namespace {

// ------------------------------------------------------------------------------------------- unary

// Each functor: f(x) and df(x, y) = dy/dx given the input x and the output y, and which of the two
// df actually reads (the node saves only those).
struct NegF {
  static constexpr const char* name = "neg";
  static constexpr bool kUsesX = false, kUsesY = false;  // what df reads: backward saves only that
  template <class T>
  static T f(T x) {
    return -x;
  }
  template <class T>
  static T df(T, T) {
    return T(-1);
  }
};
struct ExpF {
  static constexpr const char* name = "exp";
  static constexpr bool kUsesX = false, kUsesY = true;  // what df reads: backward saves only that
  template <class T>
  static T f(T x) {
    return simd::exp(x);
  }
  template <class T>
  static T df(T, T y) {
    return y;
  }
};
struct LogF {
  static constexpr const char* name = "log";
  static constexpr bool kUsesX = true, kUsesY = false;  // what df reads: backward saves only that
  template <class T>
  static T f(T x) {
    return std::log(x);
  }
  template <class T>
  static T df(T x, T) {
    return T(1) / x;
  }
};
struct SqrtF {
  static constexpr const char* name = "sqrt";
  static constexpr bool kUsesX = false, kUsesY = true;  // what df reads: backward saves only that
  template <class T>
  static T f(T x) {
    return std::sqrt(x);
  }
  template <class T>
  static T df(T, T y) {
    return T(0.5) / y;
  }
};
struct AbsF {
  static constexpr const char* name = "abs";
  static constexpr bool kUsesX = true, kUsesY = false;  // what df reads: backward saves only that
  template <class T>
  static T f(T x) {
    return std::abs(x);
  }
  template <class T>
  static T df(T x, T) {
    return x > 0 ? T(1) : (x < 0 ? T(-1) : T(0));
  }
};
struct SquareF {
  static constexpr const char* name = "square";
  static constexpr bool kUsesX = true, kUsesY = false;  // what df reads: backward saves only that
  template <class T>
  static T f(T x) {
    return x * x;
  }
  template <class T>
  static T df(T x, T) {
    return T(2) * x;
  }
};
struct TanhF {
  static constexpr const char* name = "tanh";
  static constexpr bool kUsesX = false, kUsesY = true;  // what df reads: backward saves only that
  template <class T>
  static T f(T x) {
    return simd::tanh(x);
  }
  template <class T>
  static T df(T, T y) {
    return T(1) - y * y;
  }
};
struct SigmoidF {
  static constexpr const char* name = "sigmoid";
  static constexpr bool kUsesX = false, kUsesY = true;  // what df reads: backward saves only that
  template <class T>
  static T f(T x) {
    return simd::sigmoid(x);
  }
  template <class T>
  static T df(T, T y) {
    return y * (T(1) - y);
  }
};
struct ReluF {
  static constexpr const char* name = "relu";
  static constexpr bool kUsesX = true, kUsesY = false;  // what df reads: backward saves only that
  template <class T>
  static T f(T x) {
    return x > 0 ? x : T(0);
  }
  template <class T>
  static T df(T x, T) {
    return x > 0 ? T(1) : T(0);
  }
};
struct GeluF {
  static constexpr const char* name = "gelu";
  static constexpr bool kUsesX = true, kUsesY = false;  // what df reads: backward saves only that
  template <class T>
  static T f(T x) {
    return simd::gelu(x);
  }
  template <class T>
  static T df(T x, T) {
    return simd::gelu_grad(x);
  }
};

// Parameterized unary ops carry their constants as members.
struct PowF {
  static constexpr const char* name = "pow";
  static constexpr bool kUsesX = true, kUsesY = false;  // what df reads: backward saves only that
  double p;
  template <class T>
  T f(T x) const {
    return std::pow(x, T(p));
  }
  template <class T>
  T df(T x, T) const {
    return T(p) * std::pow(x, T(p - 1));
  }
};
struct ClampF {
  static constexpr const char* name = "clamp";
  static constexpr bool kUsesX = true, kUsesY = false;  // what df reads: backward saves only that
  double lo, hi;
  template <class T>
  T f(T x) const {
    return x < T(lo) ? T(lo) : (x > T(hi) ? T(hi) : x);
  }
  template <class T>
  T df(T x, T) const {
    return x >= T(lo) && x <= T(hi) ? T(1) : T(0);
  }
};
struct AddScalarF {
  static constexpr const char* name = "add_scalar";
  static constexpr bool kUsesX = false, kUsesY = false;  // what df reads: backward saves only that
  double s;
  template <class T>
  T f(T x) const {
    return x + T(s);
  }
  template <class T>
  T df(T, T) const {
    return T(1);
  }
};
struct MulScalarF {
  static constexpr const char* name = "mul_scalar";
  static constexpr bool kUsesX = false, kUsesY = false;  // what df reads: backward saves only that
  double s;
  template <class T>
  T f(T x) const {
    return x * T(s);
  }
  template <class T>
  T df(T, T) const {
    return T(s);
  }
};
struct RDivScalarF {
  static constexpr const char* name = "rdiv_scalar";
  static constexpr bool kUsesX = true, kUsesY = true;  // what df reads: backward saves only that
  double s;
  template <class T>
  T f(T x) const {
    return T(s) / x;
  }
  template <class T>
  T df(T x, T y) const {
    return -y / x;
  }
};

template <class F>
struct UnaryNode : Node {
  F fn;
  Tensor x, y;  // contiguous input / output, saved only when F's df reads them
  explicit UnaryNode(F f) : fn(f) {}
  const char* name() const override { return F::name; }
  void backward(const Tensor& g) override {
    const Tensor& in = inputs[0];
    if (!in.requires_grad()) return;
    bool fresh;
    Tensor gin = grad_target(in, fresh);
    WM_DISPATCH(g.dtype(), T, {
      const T* xp = F::kUsesX ? x.data<T>() : nullptr;
      const T* yp = F::kUsesY ? y.data<T>() : nullptr;
      const T* gp = g.data<T>();
      T* dp = gin.data<T>();
      int64_t n = g.numel();
      parallel_for(n, 8 * n, [&](int64_t b, int64_t e) {
        if constexpr (std::is_same_v<F, GeluF>) {
          simd::gelu_grad(xp + b, gp + b, dp + b, e - b, !fresh);  // float: the table kernel
        } else if (fresh) {
          WM_SIMD
          for (int64_t i = b; i < e; ++i)
            dp[i] = gp[i] * fn.template df<T>(F::kUsesX ? xp[i] : T(0), F::kUsesY ? yp[i] : T(0));
        } else {
          WM_SIMD
          for (int64_t i = b; i < e; ++i)
            dp[i] += gp[i] * fn.template df<T>(F::kUsesX ? xp[i] : T(0), F::kUsesY ? yp[i] : T(0));
        }
      });
    });
  }
};

template <class F>
Tensor unary(const Tensor& x_in, F fn) {
  Tensor x;
  {
    NoGradGuard ng;
    x = x_in.contiguous();
  }
  Tensor y = Tensor::empty(x.shape(), x.dtype());
  WM_DISPATCH(x.dtype(), T, {
    const T* xp = x.data<T>();
    T* yp = y.data<T>();
    int64_t n = x.numel();
    parallel_for(n, 8 * n, [&](int64_t b, int64_t e) {
      if constexpr (std::is_same_v<F, GeluF>) {
        simd::gelu(xp + b, yp + b, e - b);  // float: the table kernel
      } else {
        WM_SIMD
        for (int64_t i = b; i < e; ++i) yp[i] = fn.template f<T>(xp[i]);
      }
    });
  });
  if (auto* node = record<UnaryNode<F>>(y, {x_in}, fn)) {
    if constexpr (F::kUsesX) node->x = x;
    if constexpr (F::kUsesY) node->y = y.detach();
  }
  return y;
}

// ------------------------------------------------------------------------------------------- binary

// Each functor: f(a, b), and the partials da = ∂f/∂a, db = ∂f/∂b given a, b and the output y.
struct AddF {
  static constexpr const char* name = "add";
  template <class T>
  static T f(T a, T b) {
    return a + b;
  }
  template <class T>
  static T da(T, T, T) {
    return T(1);
  }
  template <class T>
  static T db(T, T, T) {
    return T(1);
  }
};
struct SubF {
  static constexpr const char* name = "sub";
  template <class T>
  static T f(T a, T b) {
    return a - b;
  }
  template <class T>
  static T da(T, T, T) {
    return T(1);
  }
  template <class T>
  static T db(T, T, T) {
    return T(-1);
  }
};
struct MulF {
  static constexpr const char* name = "mul";
  template <class T>
  static T f(T a, T b) {
    return a * b;
  }
  template <class T>
  static T da(T, T b, T) {
    return b;
  }
  template <class T>
  static T db(T a, T, T) {
    return a;
  }
};
struct DivF {
  static constexpr const char* name = "div";
  template <class T>
  static T f(T a, T b) {
    return a / b;
  }
  template <class T>
  static T da(T, T b, T) {
    return T(1) / b;
  }
  template <class T>
  static T db(T, T b, T y) {
    return -y / b;
  }
};
struct MaxF {
  static constexpr const char* name = "maximum";
  template <class T>
  static T f(T a, T b) {
    return a >= b ? a : b;
  }
  template <class T>
  static T da(T a, T b, T) {
    return a >= b ? T(1) : T(0);
  }
  template <class T>
  static T db(T a, T b, T) {
    return a >= b ? T(0) : T(1);
  }
};
struct MinF {
  static constexpr const char* name = "minimum";
  template <class T>
  static T f(T a, T b) {
    return a <= b ? a : b;
  }
  template <class T>
  static T da(T a, T b, T) {
    return a <= b ? T(1) : T(0);
  }
  template <class T>
  static T db(T a, T b, T) {
    return a <= b ? T(0) : T(1);
  }
};

// Accumulates g·partial into the gradient of one operand, summing over the dims it was broadcast along.
template <class T, class P>
void accumulate_partial(const Tensor& operand, const Tensor& a, const Tensor& b, const Tensor& y,
                        const Tensor& g, P partial) {
  const Shape& out = g.shape();
  const T *ap = a.data<T>(), *bp = b.data<T>(), *yp = y.data<T>(), *gp = g.data<T>();
  if (a.shape() == out && b.shape() == out && a.is_contiguous() && b.is_contiguous() &&
      operand.shape() == out) {
    bool fresh;
    T* dp = grad_target(operand, fresh).data<T>();
    int64_t n = g.numel();
    parallel_for(n, 4 * n, [&](int64_t s, int64_t e) {
      if (fresh) {
        WM_SIMD
        for (int64_t i = s; i < e; ++i) dp[i] = gp[i] * partial(ap[i], bp[i], yp[i]);
      } else {
        WM_SIMD
        for (int64_t i = s; i < e; ++i) dp[i] += gp[i] * partial(ap[i], bp[i], yp[i]);
      }
    });
    return;
  }
  Tensor dst = grad_buffer(operand);
  T* dp = dst.data<T>();
  Shape dst_st = broadcast_strides(dst.shape(), dst.strides(), out);
  bool reduces = false;
  for (int i = 0; i < out.size(); ++i) reduces |= dst_st[i] == 0 && out[i] > 1;
  strided_for_each<5>(out,
                      {dst_st, broadcast_strides(a.shape(), a.strides(), out),
                       broadcast_strides(b.shape(), b.strides(), out), y.strides(), g.strides()},
                      !reduces, [&](const std::array<int64_t, 5>& o) {
                        dp[o[0]] += gp[o[4]] * partial(ap[o[1]], bp[o[2]], yp[o[3]]);
                      });
}

template <class F>
struct BinaryNode : Node {
  Tensor y;  // output (read by partials that use it, e.g. div)
  const char* name() const override { return F::name; }
  void backward(const Tensor& g) override {
    const Tensor &a = inputs[0], &b = inputs[1];
    bool a_done = false;
    if constexpr (std::is_same_v<F, AddF> || std::is_same_v<F, SubF>) {
      // ∂y/∂a = 1 and a has no gradient yet (a residual branch): a's gradient IS g, so share the buffer
      // instead of copying it. The engine drops the output's reference right after this node.
      if (a.requires_grad() && !a.impl()->grad && a.shape() == g.shape()) {
        a.impl()->grad = g.impl_ptr();
        a_done = true;
      }
    }
    WM_DISPATCH(g.dtype(), T, {
      if (a.requires_grad() && !a_done)
        accumulate_partial<T>(a, a, b, y, g, [](T av, T bv, T yv) { return F::template da<T>(av, bv, yv); });
      if (b.requires_grad())
        accumulate_partial<T>(b, a, b, y, g, [](T av, T bv, T yv) { return F::template db<T>(av, bv, yv); });
    });
  }
};

template <class F>
Tensor binary(const Tensor& a, const Tensor& b) {
  check_same_dtype(a, b, F::name);
  Shape out_shape = broadcast_shapes(a.shape(), b.shape(), F::name);
  Tensor y = Tensor::empty(out_shape, a.dtype());
  WM_DISPATCH(a.dtype(), T, {
    const T *ap = a.data<T>(), *bp = b.data<T>();
    T* yp = y.data<T>();
    int64_t n = y.numel();
    if (a.shape() == out_shape && b.shape() == out_shape && a.is_contiguous() && b.is_contiguous()) {
      parallel_for(n, 2 * n, [&](int64_t s, int64_t e) {
        WM_SIMD
        for (int64_t i = s; i < e; ++i) yp[i] = F::template f<T>(ap[i], bp[i]);
      });
    } else {
      strided_for_each<3>(
          out_shape,
          {y.strides(), broadcast_strides(a.shape(), a.strides(), out_shape),
           broadcast_strides(b.shape(), b.strides(), out_shape)},
          true, [&](const std::array<int64_t, 3>& o) { yp[o[0]] = F::template f<T>(ap[o[1]], bp[o[2]]); });
    }
  });
  if (auto* node = record<BinaryNode<F>>(y, {a, b})) node->y = y.detach();
  return y;
}

// ------------------------------------------------------------------------------------------- where

struct WhereNode : Node {
  Tensor cond;
  const char* name() const override { return "where"; }
  void backward(const Tensor& g) override {
    const Shape& out = g.shape();
    WM_DISPATCH(g.dtype(), T, {
      const T* cp = cond.data<T>();
      const T* gp = g.data<T>();
      Shape cst = broadcast_strides(cond.shape(), cond.strides(), out);
      for (int side = 0; side < 2; ++side) {
        const Tensor& in = inputs[side];
        if (!in.requires_grad()) continue;
        Tensor dst = grad_buffer(in);
        T* dp = dst.data<T>();
        Shape dst_st = broadcast_strides(dst.shape(), dst.strides(), out);
        bool reduces = false;
        for (int i = 0; i < out.size(); ++i) reduces |= dst_st[i] == 0 && out[i] > 1;
        bool pick_true = side == 0;
        strided_for_each<3>(out, {dst_st, cst, g.strides()}, !reduces, [&](const std::array<int64_t, 3>& o) {
          if ((cp[o[1]] != T(0)) == pick_true) dp[o[0]] += gp[o[2]];
        });
      }
    });
  }
};

}  // namespace

Tensor add(const Tensor& a, const Tensor& b) { return binary<AddF>(a, b); }
Tensor sub(const Tensor& a, const Tensor& b) { return binary<SubF>(a, b); }
Tensor mul(const Tensor& a, const Tensor& b) { return binary<MulF>(a, b); }
Tensor div(const Tensor& a, const Tensor& b) { return binary<DivF>(a, b); }
Tensor maximum(const Tensor& a, const Tensor& b) { return binary<MaxF>(a, b); }
Tensor minimum(const Tensor& a, const Tensor& b) { return binary<MinF>(a, b); }

Tensor add(const Tensor& a, double s) { return unary(a, AddScalarF{s}); }
Tensor mul(const Tensor& a, double s) { return unary(a, MulScalarF{s}); }
Tensor rsub(double s, const Tensor& a) { return add(neg(a), s); }
Tensor rdiv(double s, const Tensor& a) { return unary(a, RDivScalarF{s}); }

Tensor neg(const Tensor& x) { return unary(x, NegF{}); }
Tensor exp(const Tensor& x) { return unary(x, ExpF{}); }
Tensor log(const Tensor& x) { return unary(x, LogF{}); }
Tensor sqrt(const Tensor& x) { return unary(x, SqrtF{}); }
Tensor abs(const Tensor& x) { return unary(x, AbsF{}); }
Tensor pow(const Tensor& x, double p) { return unary(x, PowF{p}); }
Tensor square(const Tensor& x) { return unary(x, SquareF{}); }
Tensor tanh(const Tensor& x) { return unary(x, TanhF{}); }
Tensor sigmoid(const Tensor& x) { return unary(x, SigmoidF{}); }
Tensor relu(const Tensor& x) { return unary(x, ReluF{}); }
Tensor gelu(const Tensor& x) { return unary(x, GeluF{}); }
Tensor clamp(const Tensor& x, double lo, double hi) {
  if (lo > hi) throw std::invalid_argument("clamp: lo > hi");
  return unary(x, ClampF{lo, hi});
}

Tensor where(const Tensor& cond, const Tensor& a, const Tensor& b) {
  check_same_dtype(a, b, "where");
  check_same_dtype(cond, a, "where");
  Shape out_shape = broadcast_shapes(broadcast_shapes(cond.shape(), a.shape(), "where"), b.shape(), "where");
  Tensor y = Tensor::empty(out_shape, a.dtype());
  WM_DISPATCH(a.dtype(), T, {
    const T *cp = cond.data<T>(), *ap = a.data<T>(), *bp = b.data<T>();
    T* yp = y.data<T>();
    strided_for_each<4>(
        out_shape,
        {y.strides(), broadcast_strides(cond.shape(), cond.strides(), out_shape),
         broadcast_strides(a.shape(), a.strides(), out_shape),
         broadcast_strides(b.shape(), b.strides(), out_shape)},
        true, [&](const std::array<int64_t, 4>& o) { yp[o[0]] = cp[o[1]] != T(0) ? ap[o[2]] : bp[o[3]]; });
  });
  if (auto* node = record<WhereNode>(y, {a, b})) node->cond = cond.detach();
  return y;
}

Tensor masked_fill(const Tensor& x, const Tensor& mask, double value) {
  return where(mask, Tensor::full(Shape{}, value, x.dtype()), x);
}

}  // namespace wm
