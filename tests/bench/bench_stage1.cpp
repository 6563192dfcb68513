// Stage 1 train step of the world model at paper sizes: the adapter on all 12 frames of each sample and the
// goal, the causal encoder on t-h..t (with gradients) and on t-h+1..t+1 (the detached target), the goal
// pathway, dynamics, error head, next-latent smooth-L1 + cosine and the two error terms, backward, AdamW.
// The same work as the "stage1" entry of ../shared/anchors/torch_wmvs.py (random tensors; nothing learns).
#include <cstdio>

#include "bench_common.h"
#include "core/autograd.h"
#include "core/memory.h"
#include "core/ops/elementwise.h"
#include "core/ops/loss.h"
#include "core/ops/reduce.h"
#include "core/ops/shape_ops.h"
#include "core/optim.h"
#include "nn/world_model.h"

using namespace wm;

int main(int argc, char** argv) {
  std::vector<int> batches = {16, 64};
  int warmup = 2, iters = 10, threads = 2;
  const int code =
      bench::Args("bench_stage1",
                  "usage: bench_stage1 [--batches 16,64] [--iters 10] [--warmup 2] [--threads 2]\n"
                  "Times one Stage 1 train step of the paper-size world model (forward, backward, AdamW) on "
                  "random\n"
                  "batches and prints a Markdown table and a JSON line. Compare with\n"
                  "../shared/anchors/run_torch_anchor.sh --skip encoder stage2 deploy in the same sitting.\n")
          .integers("--batches", batches)
          .integer("--iters", iters, 1)
          .integer("--warmup", warmup)
          .integer("--threads", threads, 1)
          .parse(argc, argv);
  if (code >= 0) return code;
  omp_set_num_threads(threads);
  keep_freed_memory();  // as the wmvs tool does: scratch outside the tensor pool stays mapped
  const nn::WorldModelConfig cfg;
  nn::WorldModel model(cfg, 0);
  AdamW opt(model.param_refs(), AdamWOptions{3e-4, 0.9, 0.999, 1e-8, 0.01});
  const int64_t T = cfg.tokens(), D = cfg.latent, C = cfg.in_channels, S = cfg.image_size;
  Rng rng(1);
  std::printf("| batch | median ms | min ms | max ms | user s | sys s |\n|---:|---:|---:|---:|---:|---:|\n");
  std::string json = "{";
  for (int B : batches) {
    // frames (B·(T+1), C, S, S) = t-h..t+1 per sample, goal (B, C, S, S), q / a_prev / dt (B, T+1, ·).
    const Tensor frames = Tensor::randn({B * (T + 1), C, S, S}, rng), goal = Tensor::randn({B, C, S, S}, rng);
    const Tensor q = Tensor::randn({B, T + 1, cfg.q_dim}, rng),
                 a_prev = Tensor::randn({B, T + 1, cfg.action_dim}, rng);
    const Tensor dt = Tensor::full({B, T + 1, 1}, 0.05), e_t = Tensor::randn({B, 4}, rng),
                 e_tp1 = Tensor::randn({B, 4}, rng);
    auto step = [&] {
      opt.zero_grad();
      const Tensor v_all = model.adapter->forward(concat({frames, goal}, 0));  // (B·(T+1) + B, D)
      const Tensor v = v_all.narrow(0, 0, B * (T + 1)).reshape({B, T + 1, D});
      const Tensor v_g = v_all.narrow(0, B * (T + 1), B);
      const Tensor z_t = model.encoder->forward(v.narrow(1, 0, T), q.narrow(1, 0, T), a_prev.narrow(1, 0, T),
                                                dt.narrow(1, 0, T));
      Tensor z_tgt;
      {
        NoGradGuard no_grad;
        z_tgt = model.encoder->forward(v.narrow(1, 1, T).detach(), q.narrow(1, 1, T), a_prev.narrow(1, 1, T),
                                       dt.narrow(1, 1, T));
      }
      const Tensor z_g = model.encoder->encode_goal(v_g);
      const Tensor q_t = q.narrow(1, T - 1, 1).reshape({B, cfg.q_dim});
      const Tensor a_t = a_prev.narrow(1, T, 1).reshape({B, cfg.action_dim});
      const Tensor dt_t = dt.narrow(1, T, 1).reshape({B, 1});
      const Tensor z_pred = model.dyn->forward(z_t, q_t, mul(a_t, dt_t), dt_t);
      const Tensor l_dyn =
          add(smooth_l1_loss(z_pred, z_tgt), mean(rsub(1.0, cosine_similarity(z_pred, z_tgt, -1))));
      const Tensor l_err = add(smooth_l1_loss(model.err->forward(z_t, z_g), e_t),
                               mul(smooth_l1_loss(model.err->forward(z_pred, z_g), e_tp1), 0.5));
      Tensor loss = add(l_dyn, l_err);
      loss.backward();
      opt.step();
    };
    const bench::Timing t = bench::time_it(step, warmup, iters);
    std::printf("| %d | %.1f | %.1f | %.1f | %.2f | %.2f |\n", B, t.median_ms, t.min_ms, t.max_ms, t.user_s,
                t.sys_s);
    json += (json.size() > 1 ? ", " : "") + std::string("\"stage1_step_ms_b") + std::to_string(B) +
            "\": " + std::to_string(t.median_ms);
  }
  std::printf("%s, \"threads\": %d}\n", json.c_str(), threads);
  return 0;
}
