// matmul and linear. Backward runs GEMMs with beta = 1 straight into the gradient buffers, so
// accumulation costs nothing extra and no temporary gradient is materialized.
#include "core/ops/matmul.h"

#include "core/autograd.h"
#include "core/gemm.h"
#include "core/parallel.h"

namespace wm {

namespace {

// Row/column strides of the last two dims and the stride between consecutive matrices, for a tensor
// whose leading (batch) dims are collapsible into one. Returns false when they are not.
struct MatLayout {
  int64_t rs, cs, batch_stride;
};
bool matrix_layout(const Tensor& t, int64_t batch, MatLayout& out) {
  int nd = t.dim();
  out.rs = t.strides()[nd - 2], out.cs = t.strides()[nd - 1];
  if (batch <= 1) {
    out.batch_stride = 0;
    return true;
  }
  // Collapse dims [0, nd-2): each must step by (size of the next) × (its stride).
  int64_t expected = -1;
  for (int d = nd - 3; d >= 0; --d) {
    if (t.shape()[d] == 1) continue;
    if (expected == -1) {
      out.batch_stride = t.strides()[d];
      expected = t.strides()[d] * t.shape()[d];
    } else {
      if (t.strides()[d] != expected) return false;
      expected *= t.shape()[d];
    }
  }
  if (expected == -1) out.batch_stride = 0;
  return true;
}

Shape batch_dims(const Tensor& t) {
  Shape s;
  for (int d = 0; d < t.dim() - 2; ++d) s.push_back(t.shape()[d]);
  return s;
}

// C (batch,M,N) [+]= A (batch,M,K) · B (batch,K,N) with arbitrary matrix layouts.
template <class T>
void batched_product(int64_t batch, int64_t M, int64_t N, int64_t K, const T* A, MatLayout la, const T* B,
                     MatLayout lb, T beta, T* C, MatLayout lc) {
  gemm::gemm_batched<T>(batch, M, N, K, T(1), A, la.rs, la.cs, la.batch_stride, B, lb.rs, lb.cs,
                        lb.batch_stride, beta, C, lc.rs, lc.cs, lc.batch_stride);
}

struct MatmulNode : Node {
  const char* name() const override { return "matmul"; }
  void backward(const Tensor& g) override {
    // Operands were expanded to a common batch shape in forward; gradients of expanded operands
    // are reduced by accumulate_ through the expand node, so here every operand has g's batch dims.
    const Tensor &a = inputs[0], &b = inputs[1];
    int nd = g.dim();
    int64_t M = g.shape()[nd - 2], N = g.shape()[nd - 1], K = a.shape()[a.dim() - 1];
    int64_t batch = g.numel() / std::max<int64_t>(M * N, 1);
    MatLayout lg{N, 1, M * N}, la, lb;
    matrix_layout(a, batch, la);
    matrix_layout(b, batch, lb);
    WM_DISPATCH(g.dtype(), T, {
      if (a.requires_grad()) {
        // dA (M,K) += dC (M,N) · Bᵀ (N,K)
        bool fresh;
        Tensor ga = grad_target(a, fresh);
        MatLayout lga{K, 1, M * K};
        batched_product<T>(batch, M, K, N, g.data<T>(), lg, b.data<T>(), {lb.cs, lb.rs, lb.batch_stride},
                           fresh ? T(0) : T(1), ga.data<T>(), lga);
      }
      if (b.requires_grad()) {
        // dB (K,N) += Aᵀ (K,M) · dC (M,N)
        bool fresh;
        Tensor gb = grad_target(b, fresh);
        MatLayout lgb{N, 1, K * N};
        batched_product<T>(batch, K, N, M, a.data<T>(), {la.cs, la.rs, la.batch_stride}, g.data<T>(), lg,
                           fresh ? T(0) : T(1), gb.data<T>(), lgb);
      }
    });
  }
};

}  // namespace

Tensor matmul(const Tensor& a_in, const Tensor& b_in) {
  check_same_dtype(a_in, b_in, "matmul");
  if (a_in.dim() < 2 || b_in.dim() < 2)
    throw std::invalid_argument("matmul: operands must be at least 2-d, got " + a_in.str() + " and " +
                                b_in.str());
  int64_t M = a_in.size(-2), K = a_in.size(-1), N = b_in.size(-1);
  if (b_in.size(-2) != K)
    throw std::invalid_argument("matmul: inner dims differ: " + a_in.shape().str() + " · " +
                                b_in.shape().str());
  Shape batch = broadcast_shapes(batch_dims(a_in), batch_dims(b_in), "matmul");
  Shape a_shape = batch, b_shape = batch, out_shape = batch;
  a_shape.push_back(M), a_shape.push_back(K);
  b_shape.push_back(K), b_shape.push_back(N);
  out_shape.push_back(M), out_shape.push_back(N);
  int64_t nbatch = batch.numel();
  // Broadcast batch dims by expanding (a view), then make each operand's batch dims collapsible.
  Tensor a = a_in.shape() == a_shape ? a_in : a_in.expand(a_shape);
  Tensor b = b_in.shape() == b_shape ? b_in : b_in.expand(b_shape);
  MatLayout la, lb;
  if (!matrix_layout(a, nbatch, la)) {
    a = a.contiguous();
    matrix_layout(a, nbatch, la);
  }
  if (!matrix_layout(b, nbatch, lb)) {
    b = b.contiguous();
    matrix_layout(b, nbatch, lb);
  }
  Tensor out = Tensor::empty(out_shape, a.dtype());
  WM_DISPATCH(a.dtype(), T, {
    batched_product<T>(nbatch, M, N, K, a.data<T>(), la, b.data<T>(), lb, T(0), out.data<T>(), {N, 1, M * N});
  });
  record<MatmulNode>(out, {a, b});
  return out;
}

namespace {

struct LinearNode : Node {
  const char* name() const override { return "linear"; }
  void backward(const Tensor& g) override {
    const Tensor &x = inputs[0], &w = inputs[1], &bias = inputs[2];
    int64_t out_f = w.shape()[0], in_f = w.shape()[1];
    int64_t rows = g.numel() / std::max<int64_t>(out_f, 1);
    WM_DISPATCH(g.dtype(), T, {
      const T* gp = g.data<T>();  // g (rows, out)
      if (x.requires_grad()) {
        // dx (rows,in) += g (rows,out) · w (out,in)
        bool fresh;
        Tensor gx = grad_target(x, fresh);
        gemm::gemm<T>(rows, in_f, out_f, T(1), gp, out_f, 1, w.data<T>(), w.strides()[0], w.strides()[1],
                      fresh ? T(0) : T(1), gx.data<T>(), in_f, 1);
      }
      const bool bias_grad = bias.defined() && bias.requires_grad();
      bool bias_done = false;
      if (w.requires_grad()) {
        // dw (out,in) += gᵀ (out,rows) · x (rows,in); x was made row-contiguous in forward. The bias
        // gradient, the column sums of g, is the row sums of gᵀ: added up while the product packs gᵀ, in row
        // order.
        bool fresh;
        Tensor gw = grad_target(w, fresh);
        gemm::GemmFusion<T> fusion;
        if (bias_grad) {
          bool bias_fresh;
          fusion.a_row_sums = grad_target(bias, bias_fresh).data<T>();
          fusion.a_row_sums_fresh = bias_fresh;
          bias_done = true;
        }
        gemm::gemm_fused<T>(out_f, in_f, rows, gp, 1, out_f, x.data<T>(), in_f, 1, fresh ? T(0) : T(1),
                            gw.data<T>(), in_f, fusion);
      }
      if (bias_grad && !bias_done) {
        // db (out) += column sums of g; threads own disjoint column ranges, rows summed in order.
        bool fresh;
        T* db = grad_target(bias, fresh).data<T>();
        parallel_for(out_f, rows * out_f, [&](int64_t c0, int64_t c1) {
          if (fresh) std::fill(db + c0, db + c1, T(0));
          for (int64_t r = 0; r < rows; ++r) {
            const T* row = gp + r * out_f;
            WM_SIMD
            for (int64_t c = c0; c < c1; ++c) db[c] += row[c];
          }
        });
      }
    });
  }
};

}  // namespace

Tensor linear(const Tensor& x_in, const Tensor& w, const Tensor& bias) {
  check_same_dtype(x_in, w, "linear");
  if (w.dim() != 2) throw std::invalid_argument("linear: weight must be 2-d (out,in), got " + w.str());
  if (x_in.dim() < 1 || x_in.size(-1) != w.shape()[1])
    throw std::invalid_argument("linear: input " + x_in.shape().str() + " does not end in weight " +
                                w.shape().str() + "'s in_features " + std::to_string(w.shape()[1]));
  int64_t out_f = w.shape()[0], in_f = w.shape()[1];
  if (bias.defined()) {
    check_same_dtype(x_in, bias, "linear");
    if (bias.dim() != 1 || bias.shape()[0] != out_f)
      throw std::invalid_argument("linear: bias " + bias.shape().str() + " does not match weight " +
                                  w.shape().str());
  }
  Tensor x = x_in.contiguous();
  Shape out_shape = x.shape();
  out_shape[out_shape.size() - 1] = out_f;
  Tensor out = Tensor::empty(out_shape, x.dtype());
  int64_t rows = x.numel() / std::max<int64_t>(in_f, 1);
  WM_DISPATCH(x.dtype(), T, {
    T* op = out.data<T>();
    // out (rows,out) = x (rows,in) · wᵀ (in,out)
    gemm::gemm<T>(rows, out_f, in_f, T(1), x.data<T>(), in_f, 1, w.data<T>(), w.strides()[1], w.strides()[0],
                  T(0), op, out_f, 1);
    if (bias.defined()) {
      Tensor bc = bias.contiguous();
      const T* bp = bc.data<T>();
      parallel_for(rows, rows * out_f, [&](int64_t r0, int64_t r1) {
        for (int64_t r = r0; r < r1; ++r) {
          T* row = op + r * out_f;
          WM_SIMD
          for (int64_t c = 0; c < out_f; ++c) row[c] += bp[c];
        }
      });
    }
  });
  record<LinearNode>(out, {x, w, bias});
  return out;
}

}  // namespace wm
