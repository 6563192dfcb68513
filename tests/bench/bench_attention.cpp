// Float32 timings of layer norm and attention at the world model's training shapes (batch 64 × 11 tokens,
// d 256, 8 heads of 32). Prints a Markdown table: median (and minimum) of 50 timed runs after a warm-up,
// with one thread and with all threads. The minimum is shown because on a shared machine a descheduled
// OpenMP thread can stretch single runs by a whole time slice.
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <functional>
#include <string>
#include <vector>

#include "bench_common.h"
#include "core/autograd.h"
#include "core/ops/attention.h"
#include "core/ops/layer_norm.h"
#include "core/parallel.h"
#include "core/tensor.h"

using namespace wm;

namespace {

struct Timing {
  double median, min;
};

Timing time_us(const std::function<void()>& fn, int warmup = 10, int runs = 50) {
  for (int i = 0; i < warmup; ++i) fn();
  std::vector<double> t;
  for (int i = 0; i < runs; ++i) {
    auto t0 = std::chrono::steady_clock::now();
    fn();
    t.push_back(std::chrono::duration<double, std::micro>(std::chrono::steady_clock::now() - t0).count());
  }
  std::sort(t.begin(), t.end());
  return {t[runs / 2], t[0]};
}

const int kAllThreads = omp_get_max_threads();

void row(const char* what, const char* shape, const std::function<void()>& fn) {
  omp_set_num_threads(1);
  Timing one = time_us(fn);
  omp_set_num_threads(kAllThreads);
  Timing all = time_us(fn);
  std::printf("| %s | %s | %.1f (%.1f) | %.1f (%.1f) |\n", what, shape, one.median, one.min, all.median,
              all.min);
}

}  // namespace

int main(int argc, char** argv) {
  const int code =
      bench::Args(
          "bench_attention",
          "usage: bench_attention\n"
          "Times float32 layer_norm on (704,256) and attention at B=64, H=8, T=11, Dh=32 (forward, and\n"
          "forward + backward), median (min) of 50 after warm-up, on 1 thread and on all threads.\n")
          .parse(argc, argv);
  if (code >= 0) return code;
  Rng rng(1);
  std::printf("| op (float32) | shape | 1 thread: median (min) µs | %d threads: median (min) µs |\n",
              kAllThreads);
  std::printf("|---|---|---|---|\n");

  // Layer norm (704,256) with affine parameters.
  {
    Tensor x = Tensor::randn({704, 256}, rng), w = Tensor::randn({256}, rng), b = Tensor::randn({256}, rng);
    Tensor g = Tensor::randn({704, 256}, rng);
    x.set_requires_grad(), w.set_requires_grad(), b.set_requires_grad();
    row("layer_norm fwd (no grad)", "(704,256)", [&] {
      NoGradGuard ng;
      layer_norm(x, w, b);
    });
    row("layer_norm fwd+bwd", "(704,256)", [&] {
      x.clear_grad(), w.clear_grad(), b.clear_grad();
      layer_norm(x, w, b).backward(g);
    });
  }

  // Attention B 64, H 8, T 11, Dh 32.
  const int64_t B = 64, H = 8, T = 11, Dh = 32;
  {
    Tensor q = Tensor::randn({B, H, T, Dh}, rng), k = Tensor::randn({B, H, T, Dh}, rng);
    Tensor v = Tensor::randn({B, H, T, Dh}, rng), g = Tensor::randn({B, H, T, Dh}, rng);
    q.set_requires_grad(), k.set_requires_grad(), v.set_requires_grad();
    row("attention fwd (no grad)", "(64,8,11,32)", [&] {
      NoGradGuard ng;
      scaled_dot_product_attention(q, k, v);
    });
    row("attention fwd+bwd", "(64,8,11,32)", [&] {
      q.clear_grad(), k.clear_grad(), v.clear_grad();
      scaled_dot_product_attention(q, k, v).backward(g);
    });
    row("attention fwd+bwd, causal", "(64,8,11,32)", [&] {
      q.clear_grad(), k.clear_grad(), v.clear_grad();
      scaled_dot_product_attention(q, k, v, true).backward(g);
    });
  }
  // The model's layout: q/k/v are permuted views of one fused projection (B,T,3,H,Dh); the timing includes
  // the views' backward into the fused gradient.
  {
    Tensor qkv = Tensor::randn({B, T, 3, H, Dh}, rng);
    Tensor g = Tensor::randn({B, H, T, Dh}, rng);
    qkv.set_requires_grad();
    row("attention fwd+bwd, fused qkv views", "(64,11,3,8,32)", [&] {
      qkv.clear_grad();
      Tensor q = qkv.select(2, 0).permute({0, 2, 1, 3});
      Tensor k = qkv.select(2, 1).permute({0, 2, 1, 3});
      Tensor v = qkv.select(2, 2).permute({0, 2, 1, 3});
      scaled_dot_product_attention(q, k, v).backward(g);
    });
  }
  // What the Transformer layers run: causal self-attention straight from the fused projection (B,T,3·D).
  {
    Tensor qkv = Tensor::randn({B, T, 3 * H * Dh}, rng);
    Tensor g = Tensor::randn({B, T, H * Dh}, rng);
    qkv.set_requires_grad();
    row("self_attention_qkv fwd (no grad), causal", "(64,11,768)", [&] {
      NoGradGuard ng;
      self_attention_qkv(qkv, int(H), true);
    });
    row("self_attention_qkv fwd+bwd, causal", "(64,11,768)", [&] {
      qkv.clear_grad();
      self_attention_qkv(qkv, int(H), true).backward(g);
    });
  }
  return 0;
}
