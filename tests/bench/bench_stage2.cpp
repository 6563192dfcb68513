// Stage 2 train step at paper sizes: the frozen world model's adapter on the 11 history frames of each
// sample and the goal and its causal encoder (no gradients), then K = 3 imagined steps of policy → dynamics
// → error head with gradients flowing through the frozen dynamics and error head into the policy, the four
// loss terms, backward, AdamW on the policy. The same work as the "stage2" entry of
// ../shared/anchors/torch_wmvs.py (random tensors shaped as its stage2_batch; nothing learns).
// With --latents cached (or both) it times the step as `wmvs train` runs it: z_t and z_g gathered from the
// Stage2LatentCache (computed once before training), so the frozen adapter and encoder do not run.
#include <cstdio>

#include "bench_common.h"
#include "core/autograd.h"
#include "core/memory.h"
#include "core/ops/shape_ops.h"
#include "core/optim.h"
#include "nn/policy.h"
#include "nn/world_model.h"
#include "train/stage2_loss.h"

using namespace wm;

int main(int argc, char** argv) {
  std::vector<int> batches = {16, 64};
  int warmup = 2, iters = 10, threads = 2;
  std::string latents_mode = "full";
  const int code =
      bench::Args(
          "bench_stage2",
          "usage: bench_stage2 [--batches 16,64] [--iters 10] [--warmup 2] [--threads 2]\n"
          "                    [--latents full|cached|both]\n"
          "Times one Stage 2 train step of the paper-size policy on the frozen paper-size world model\n"
          "(frozen adapter + encoder forward, K = 3 imagined steps with gradients through dynamics and "
          "error\n"
          "head, backward, AdamW) on random batches and prints a Markdown table and a JSON line. Compare "
          "with\n"
          "../shared/anchors/run_torch_anchor.sh --skip encoder stage1 deploy in the same sitting.\n"
          "--latents cached: the step on latents computed beforehand, as `wmvs train` runs it (the frozen\n"
          "world model's z_t, z_g come from its latent cache); compare with "
          "tests/bench/torch_stage2_cached.py.\n"
          "both: the full step, then the cached one.\n")
          .integers("--batches", batches)
          .integer("--iters", iters, 1)
          .integer("--warmup", warmup)
          .text("--latents", latents_mode, {"full", "cached", "both"})
          .integer("--threads", threads, 1)
          .parse(argc, argv);
  if (code >= 0) return code;
  omp_set_num_threads(threads);
  keep_freed_memory();  // as the wmvs tool does: scratch outside the tensor pool stays mapped
  const nn::WorldModelConfig cfg;
  nn::WorldModel wm(cfg, 0);
  wm.freeze();
  wm.eval();
  nn::Policy policy(nn::PolicyConfig{}, 1);
  AdamW opt(policy.param_refs(), AdamWOptions{3e-4, 0.9, 0.999, 1e-8, 0.01});
  const train::Stage2LossConfig loss_cfg;  // K = 3, ρ = 0.9, ε = 0.02, λ = 1, 1, 0.05
  const int64_t T = cfg.tokens(), C = cfg.in_channels, S = cfg.image_size;
  Rng rng(1);
  std::printf(
      "| batch | step | median ms | min ms | max ms | user s | sys s "
      "|\n|---:|---|---:|---:|---:|---:|---:|\n");
  std::string json = "{";
  for (int B : batches) {
    // The reference's stage2_batch: frames (B,T,C,S,S) = t-h..t, goal (B,C,S,S), q / a_prev / dt (B,T,·),
    // a_D (B,7), dt_t (B,1), e_t, e_tp1 (B,4). As a WindowBatch: B·T frames then B goals; the t+1 token
    // of each sample (unused by Stage 2) points at frame t, so the adapter sees exactly B·T + B maps.
    train::WindowBatch b;
    b.B = B, b.L = T;
    b.images = Tensor::randn({B * T + B, C, S, S}, rng);
    std::vector<int64_t> rows, goals;
    for (int64_t s = 0; s < B; ++s) {
      for (int64_t j = 0; j <= T; ++j) rows.push_back(s * T + std::min(j, T - 1));
      goals.push_back(B * T + s);
    }
    b.token_rows = Index(rows), b.goal_rows = Index(goals);
    b.q = Tensor::randn({B, T + 1, cfg.q_dim}, rng),
    b.a_prev = Tensor::randn({B, T + 1, cfg.action_dim}, rng);
    b.dt = Tensor::full({B, T + 1, 1}, 0.05);
    b.q_t = b.q.select(1, T - 1).contiguous(), b.a_t = Tensor::randn({B, cfg.action_dim}, rng);
    b.dt_t = Tensor::full({B, 1}, 0.05);
    b.e_t = Tensor::randn({B, 4}, rng), b.e_tp1 = Tensor::randn({B, 4}, rng);
    b.m_t = Tensor::ones({B, 1}), b.m_tp1 = Tensor::ones({B, 1});
    // Computed once, outside the timing, and only when the cached step is timed.
    const train::Stage2Latents latents =
        latents_mode == "full" ? train::Stage2Latents{} : train::stage2_latents(wm, b);
    for (const bool on_cache : {false, true}) {
      if (on_cache ? latents_mode == "full" : latents_mode == "cached") continue;
      auto step = [&] {
        opt.zero_grad();
        const train::Stage2Outputs o =
            train::stage2_forward(wm, policy, b, loss_cfg, on_cache ? &latents : nullptr);
        o.loss.backward();
        opt.step();
      };
      const bench::Timing t = bench::time_it(step, warmup, iters);
      std::printf("| %d | %s | %.1f | %.1f | %.1f | %.2f | %.2f |\n", B, on_cache ? "cached" : "full",
                  t.median_ms, t.min_ms, t.max_ms, t.user_s, t.sys_s);
      json += (json.size() > 1 ? ", " : "") +
              std::string(on_cache ? "\"stage2_cached_step_ms_b" : "\"stage2_step_ms_b") + std::to_string(B) +
              "\": " + std::to_string(t.median_ms);
    }
  }
  std::printf("%s, \"threads\": %d}\n", json.c_str(), threads);
  for (const NamedTensor& p : wm.named_parameters())
    if (p.tensor.grad().defined()) {
      std::fprintf(stderr, "bench_stage2: the frozen world model received a gradient (%s)\n", p.name.c_str());
      return 1;
    }
  return 0;
}
