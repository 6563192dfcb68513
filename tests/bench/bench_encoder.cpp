// The temporal encoder's Transformer stack alone (8 pre-norm layers, d 256, 8 heads, FF 512, GELU, causal)
// on B x 11 tokens: forward + backward + AdamW step, the same work as the "encoder" entry of
// ../shared/anchors/torch_wmvs.py (loss = mean(y²)).
#include <cstdio>

#include "bench_common.h"
#include "core/ops/elementwise.h"
#include "core/ops/reduce.h"
#include "core/optim.h"
#include "nn/transformer.h"

using namespace wm;

namespace {
// Forward FLOPs of the stack, counted exactly as the PyTorch anchor counts them.
double stack_flops(int64_t L, int64_t D, int64_t FF, int layers) {
  double per = 2.0 * L * D * 3 * D + 2.0 * L * D * D + 2.0 * 2 * L * D * FF + 2.0 * 2 * L * L * D;
  return layers * per;
}
}  // namespace

int main(int argc, char** argv) {
  std::vector<int> batches = {16, 64};
  int warmup = 3, iters = 10, threads = 2, T = 11;
  const int code =
      bench::Args("bench_encoder",
                  "usage: bench_encoder [--batches 16,64] [--iters 10] [--warmup 3] [--threads 2]\n"
                  "Times forward + backward + AdamW of the 8-layer causal Transformer stack (d 256, "
                  "8 heads, FF 512)\n"
                  "on B x 11 tokens and prints a Markdown table and a JSON line.\n")
          .integers("--batches", batches)
          .integer("--iters", iters, 1)
          .integer("--warmup", warmup)
          .integer("--threads", threads, 1)
          .parse(argc, argv);
  if (code >= 0) return code;
  omp_set_num_threads(threads);
  Rng rng(0);
  nn::TransformerConfig cfg{256, 8, 512, 8, true};
  nn::TransformerEncoder enc(cfg, rng);
  AdamW opt(enc.param_refs(), AdamWOptions{3e-4, 0.9, 0.999, 1e-8, 0.01});
  std::printf("| batch | median ms | min ms | max ms | GFLOP/step | GFLOP/s | user s | sys s |\n");
  std::printf("|---:|---:|---:|---:|---:|---:|---:|---:|\n");
  std::string json = "{";
  for (int B : batches) {
    Tensor x = Tensor::randn({B, T, 256}, rng);
    auto step = [&] {
      opt.zero_grad();
      Tensor y = enc.forward(x);
      Tensor loss = mean(square(y));
      loss.backward();
      opt.step();
    };
    bench::Timing t = bench::time_it(step, warmup, iters);
    double gflop = 3 * B * stack_flops(T, 256, 512, 8) / 1e9;
    std::printf("| %d | %.2f | %.2f | %.2f | %.2f | %.1f | %.2f | %.2f |\n", B, t.median_ms, t.min_ms,
                t.max_ms, gflop, gflop / t.median_ms * 1e3, t.user_s, t.sys_s);
    json += (json.size() > 1 ? ", " : "") + std::string("\"encoder_step_ms_b") + std::to_string(B) +
            "\": " + std::to_string(t.median_ms);
  }
  std::printf("%s, \"threads\": %d}\n", json.c_str(), threads);
  return 0;
}
