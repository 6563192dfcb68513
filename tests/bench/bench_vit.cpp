// DINOv2 ViT-S/14 forward (Dinov2Backbone::describe) on one 448×448 image with random weights of the real
// architecture: 1025 tokens through 12 blocks. Same work as `tests/torch_reference/dinov2_ref.py bench`.
#include <unistd.h>

#include <cstdio>
#include <filesystem>

#include "bench_common.h"
#include "core/rng.h"
#include "core/safetensors.h"
#include "nn/backbone/dinov2.h"

using namespace wm;
using nn::Dinov2Backbone;

namespace {
// Forward FLOPs (multiply-adds × 2) of the GEMMs: patch embedding, qkv, scores, ×V, proj, MLP.
double forward_flops() {
  const double T = Dinov2Backbone::kTokens, D = Dinov2Backbone::kDim, F = Dinov2Backbone::kMlp;
  double patch = 2.0 * Dinov2Backbone::kPatches * 588 * D;
  double block = 2 * T * D * 3 * D + 2 * 2 * T * T * D + 2 * T * D * D + 2 * 2 * T * D * F;
  return patch + Dinov2Backbone::kDepth * block;
}
}  // namespace

int main(int argc, char** argv) {
  int warmup = 2, iters = 10, threads = 2;
  bool hf = false;
  const int code =
      bench::Args(
          "bench_vit",
          "usage: bench_vit [--iters 10] [--warmup 2] [--threads 2] [--hf-pos]\n"
          "Times Dinov2Backbone::describe (DINOv2 ViT-S/14, 448x448 image, 1025 tokens, random weights)\n"
          "and prints a Markdown table row and a JSON line. --hf-pos uses the Hugging Face position\n"
          "interpolation (same cost).\n")
          .integer("--iters", iters, 1)
          .integer("--warmup", warmup)
          .integer("--threads", threads, 1)
          .flag("--hf-pos", hf)
          .parse(argc, argv);
  if (code >= 0) return code;
  omp_set_num_threads(threads);

  // Through a real file, as the runtime loads it.
  std::string path = (std::filesystem::temp_directory_path() /
                      ("wmvs_bench_vit_" + std::to_string(::getpid()) + ".safetensors"))
                         .string();
  save_safetensors(path, nn::random_dinov2_weights(1));
  double t0 = bench::now_ms();
  Dinov2Backbone net(path,
                     {hf ? nn::PosEmbedInterpolation::kHuggingFace : nn::PosEmbedInterpolation::kOriginal});
  double load_ms = bench::now_ms() - t0;
  std::filesystem::remove(path);

  Rng rng(2);
  std::vector<uint8_t> image(size_t(nn::kBackboneInput) * nn::kBackboneInput * 3);
  for (auto& p : image) p = uint8_t(rng.below(256));
  std::vector<float> out(size_t(nn::kBackboneGrid) * nn::kBackboneGrid * net.dim());
  nn::RgbView view{image.data(), nn::kBackboneInput, nn::kBackboneInput, 3 * nn::kBackboneInput};
  bench::Timing t = bench::time_it([&] { net.describe(view, out.data()); }, warmup, iters);

  double gflop = forward_flops() / 1e9;
  std::printf(
      "| model | threads | median ms | min ms | max ms | GFLOP | GFLOP/s | user s | sys s | load ms |\n");
  std::printf("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
  std::printf("| dinov2_vits14 448px | %d | %.1f | %.1f | %.1f | %.1f | %.1f | %.2f | %.2f | %.0f |\n",
              threads, t.median_ms, t.min_ms, t.max_ms, gflop, gflop / t.median_ms * 1e3, t.user_s, t.sys_s,
              load_ms);
  std::printf("{\"vit_forward_ms\": %.2f, \"gflops\": %.1f, \"threads\": %d}\n", t.median_ms,
              gflop / t.median_ms * 1e3, threads);
  return 0;
}
