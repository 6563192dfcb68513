// VSNet-E2H timings at the default config (configs/baselines/vsnet.json's network): one training step
// (4 trajectories × 8 frames → 256 pairs: trunk forward + backward on 32 images of 128×96, head on the
// pairs) and the runtime estimator's predict() on a 640×480 frame (downscale + trunk + head, no tape).
// Median over --reps after a warm-up; one Markdown row per thread count.
//
//   bench_vsnet [--weights DIR/vsnet.safetensors] [--reps 10] [--threads 1,2]
#include <filesystem>

#include "bench_common.h"
#include "core/memory.h"
#include "core/ops/reduce.h"
#include "core/ops/shape_ops.h"
#include "train/vsnet_estimator.h"

using namespace wm;

int main(int argc, char** argv) {
  keep_freed_memory();
  std::string weights;
  int reps = 10;
  std::vector<int> threads{1, 2};
  const int code =
      bench::Args(
          "bench_vsnet",
          "usage: bench_vsnet [--weights DIR/vsnet.safetensors] [--reps 10] [--threads 1,2]\n"
          "Times one VSNet-E2H training step at the default config (4 trajectories x 8 frames, 256\n"
          "pairs) and the runtime estimator's predict() on a 640x480 frame, median over --reps after a\n"
          "warm-up, one Markdown row per thread count. Without --weights the network is freshly\n"
          "initialized (the timing does not depend on the values).\n")
          .text("--weights", weights)
          .integer("--reps", reps, 1)
          .integers("--threads", threads)
          .parse(argc, argv);
  if (code >= 0) return code;
  const nn::VsNetConfig cfg;
  nn::VsNet net(cfg, 0);
  if (weights.empty()) {  // freshly initialized weights: the timing does not depend on their values
    weights = (std::filesystem::temp_directory_path() / "bench_vsnet.safetensors").string();
    train::VsNetWeightsInfo info;
    info.model = cfg;
    train::save_vsnet_weights(weights, net, info);
  }
  train::VsnetEstimator est = train::VsnetEstimator::load(weights);
  const nn::VsNetConfig& m = est.info().model;
  Rng rng(1);
  cv::Mat goal(est.info().frame_height, est.info().frame_width, CV_8UC3), cur = goal.clone();
  cv::randu(goal, 0, 256), cv::randu(cur, 0, 256);
  std::vector<uint8_t> images(size_t(32 * 3 * cfg.image_height * cfg.image_width));
  for (uint8_t& v : images) v = uint8_t(rng.below(256));
  std::vector<int64_t> a, b;
  for (int g = 0; g < 4; ++g)
    for (int i = 0; i < 8; ++i)
      for (int j = 0; j < 8; ++j) a.push_back(g * 8 + i), b.push_back(g * 8 + j);
  std::printf("VSNet-E2H, %lld parameters, input %lldx%lld\n\n", (long long)net.num_parameters(),
              (long long)m.image_width, (long long)m.image_height);
  std::printf(
      "| threads | training step, 32 images / 256 pairs (ms) | predict, 640×480 frame (ms) | set_goal (ms) "
      "|\n"
      "|---|---|---|---|\n");
  for (int t : threads) {
    omp_set_num_threads(t);
    const bench::Timing step = bench::time_it(
        [&] {
          std::vector<const uint8_t*> ptr;
          for (int i = 0; i < 32; ++i)
            ptr.push_back(images.data() + size_t(i) * 3 * cfg.image_height * cfg.image_width);
          net.zero_grad();
          const Tensor F = net.features(nn::vsnet_input(ptr, cfg.image_height, cfg.image_width));  // (32,F)
          const nn::VsNetOutput o = net.head(index_select(F, 0, Index(a)), index_select(F, 0, Index(b)));
          sum(concat({o.t, o.q}, 1)).backward();
        },
        2, reps);
    const bench::Timing goal_t = bench::time_it([&] { est.set_goal(goal); }, 2, reps);
    const bench::Timing pred = bench::time_it([&] { est.predict(cur); }, 2, reps);
    std::printf("| %d | %.1f | %.2f | %.2f |\n", t, step.median_ms, pred.median_ms, goal_t.median_ms);
  }
  return 0;
}
