// Forward + backward timing of the visual adapter's layer stack in float32, one Markdown table row per
// layer: input (N,33,32,32) -> dw3x3(33) -> pw 33->64 -> GN(8,64)+GELU -> dw3x3/2(64) -> pw 64->128
// -> GN+GELU -> dw3x3/2(128) -> pw 128->128 -> GN+GELU, plus the 32x32 -> 8x8 adaptive pool. GN+GELU is
// the fused group_norm_gelu the adapter runs.
// Each layer runs on its own leaf inputs (the first layer's input is data and needs no gradient), so a
// row is that op's forward (with graph recording) and its backward alone. Median over --reps runs after
// a warm-up. "backward" is y.backward(gy) as training runs it (including the engine seeding y's gradient
// buffer); "op's own backward" calls the op's Node directly, i.e. the kernels of this op alone.
//
//   bench_adapter_convs [--n 832] [--reps 10] [--threads 2] [--filter SUBSTRING]
#include <omp.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <functional>
#include <string>
#include <vector>

#include "bench_common.h"
#include "core/autograd.h"
#include "core/memory.h"
#include "core/ops/conv.h"
#include "core/ops/group_norm.h"
#include "core/ops/pool.h"

using namespace wm;

namespace {

double now_ms() {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now().time_since_epoch())
      .count();
}

double median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v.size() % 2 ? v[v.size() / 2] : 0.5 * (v[v.size() / 2 - 1] + v[v.size() / 2]);
}

struct Layer {
  std::string name;
  Shape in;
  bool input_grad;
  std::vector<Shape> params;                                           // leaves that need gradients
  std::function<Tensor(const Tensor&, const std::vector<Tensor>&)> f;  // forward
  double gflop_fwd = 0, gflop_bwd = 0;                                 // conv layers only
};

Layer conv_layer(const std::string& name, Shape in, int64_t c_out, int k, int stride, int pad, int groups,
                 bool input_grad) {
  const int64_t n = in[0], c_in = in[1];
  const int64_t ho = (in[2] + 2 * pad - k) / stride + 1, wo = (in[3] + 2 * pad - k) / stride + 1;
  const double macs = double(n) * c_out * (c_in / groups) * k * k * ho * wo;
  Layer l{name,
          in,
          input_grad,
          {{c_out, c_in / groups, k, k}, {c_out}},
          [=](const Tensor& x, const std::vector<Tensor>& p) {
            return conv2d(x, p[0], p[1], stride, pad, groups);
          }};
  l.gflop_fwd = 2 * macs / 1e9;
  l.gflop_bwd = (input_grad ? 4 : 2) * macs / 1e9;
  return l;
}

Layer gn_gelu_layer(Shape in) {
  return Layer{
      "GN(8," + std::to_string(in[1]) + ")+GELU",
      in,
      true,
      {{in[1]}, {in[1]}},
      [](const Tensor& x, const std::vector<Tensor>& p) { return group_norm_gelu(x, 8, p[0], p[1]); }};
}

}  // namespace

int main(int argc, char** argv) {
  int64_t n = 832;
  int reps = 10, threads = 2;
  std::string filter;
  const int code =
      bench::Args(
          "bench_adapter_convs",
          "usage: bench_adapter_convs [--n 832] [--reps 10] [--threads 2] [--filter SUBSTRING]\n"
          "Times each layer of the visual adapter's stack (forward and backward, float32) on a batch\n"
          "of --n maps, one Markdown row per layer; --filter keeps the rows whose name\n"
          "contains SUBSTRING.\n")
          .integer("--n", n, int64_t(1))
          .integer("--reps", reps, 1)
          .integer("--threads", threads, 1)
          .text("--filter", filter)
          .parse(argc, argv);
  if (code >= 0) return code;
  omp_set_num_threads(threads);

  std::vector<Layer> layers = {
      conv_layer("dw3x3(33)", {n, 33, 32, 32}, 33, 3, 1, 1, 33, /*input_grad=*/false),
      conv_layer("pw 33->64", {n, 33, 32, 32}, 64, 1, 1, 0, 1, true),
      gn_gelu_layer({n, 64, 32, 32}),
      conv_layer("dw3x3/2(64)", {n, 64, 32, 32}, 64, 3, 2, 1, 64, true),
      conv_layer("pw 64->128", {n, 64, 16, 16}, 128, 1, 1, 0, 1, true),
      gn_gelu_layer({n, 128, 16, 16}),
      conv_layer("dw3x3/2(128)", {n, 128, 16, 16}, 128, 3, 2, 1, 128, true),
      conv_layer("pw 128->128", {n, 128, 8, 8}, 128, 1, 1, 0, 1, true),
      gn_gelu_layer({n, 128, 8, 8}),
      Layer{"adaptive_avg_pool2d 32->8",
            {n, 33, 32, 32},
            true,
            {},
            [](const Tensor& x, const std::vector<Tensor>&) { return adaptive_avg_pool2d(x, 8, 8); }},
  };

  std::printf("float32, N = %lld, %d threads, median of %d after 2 warm-up runs (ms)\n\n", (long long)n,
              threads, reps);
  std::printf(
      "| layer | input | output | forward | backward | fwd+bwd | GFLOP/s (fwd+bwd) | op's own backward |\n");
  std::printf("|---|---|---|---:|---:|---:|---:|---:|\n");
  double total_f = 0, total_b = 0, total_o = 0;
  Rng rng(1);
  for (const Layer& l : layers) {
    if (!filter.empty() && l.name.find(filter) == std::string::npos) continue;
    Tensor x = Tensor::randn(l.in, rng);
    if (l.input_grad) x.set_requires_grad(true);
    std::vector<Tensor> params;
    for (const Shape& s : l.params)
      params.push_back(Tensor::randn(s, rng, DType::F32, 0.1).set_requires_grad(true));
    Shape out_shape;
    {
      NoGradGuard ng;
      out_shape = l.f(x, params).shape();
    }
    Tensor gy = Tensor::randn(out_shape, rng);
    std::vector<double> tf, tb, to;
    for (int r = 0; r < reps + 2; ++r) {
      x.clear_grad();
      for (Tensor& p : params) p.clear_grad();
      const double t0 = now_ms();
      Tensor y = l.f(x, params);
      const double t1 = now_ms();
      y.backward(gy);
      const double t2 = now_ms();
      // The op's own backward (its Node), without the engine's seeding of the output gradient.
      x.clear_grad();
      for (Tensor& p : params) p.clear_grad();
      Tensor y2 = l.f(x, params);
      const double t3 = now_ms();
      y2.grad_fn()->backward(gy);
      const double t4 = now_ms();
      if (r >= 2) tf.push_back(t1 - t0), tb.push_back(t2 - t1), to.push_back(t4 - t3);
    }
    const double f = median(tf), b = median(tb), o = median(to);
    total_f += f, total_b += b, total_o += o;
    char gflops[32] = "–";
    if (l.gflop_fwd > 0)
      std::snprintf(gflops, sizeof gflops, "%.1f", (l.gflop_fwd + l.gflop_bwd) / ((f + b) / 1e3));
    std::printf("| %s | %s | %s | %.1f | %.1f | %.1f | %s | %.1f |\n", l.name.c_str(), l.in.str().c_str(),
                out_shape.str().c_str(), f, b, f + b, gflops, o);
    std::fflush(stdout);
    CachingAllocator::instance().empty_cache();
  }
  std::printf("| **total** | | | %.1f | %.1f | %.1f | | %.1f |\n", total_f, total_b, total_f + total_b,
              total_o);
  return 0;
}
