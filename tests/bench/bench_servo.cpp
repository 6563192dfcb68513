// The runtime's control-cycle latency at paper sizes, split into the backbone/perception part (descriptors of
// the 640×480 frame, causal tracking against the goal, channel map) and the model part (adapter on the new
// frame, temporal encoder over the 11-keyframe ring buffer, error head, policy): what one ServoLoop control
// cycle computes, minus the camera. The model part is the work of the "deploy" entry of
// ../shared/anchors/torch_wmvs.py (random paper-size weights; nothing learns).
#include <cstdio>
#include <filesystem>

#include "bench_common.h"
#include "bench_servo_rig.h"
#include "deploy/runtime/servo_controller.h"
#include "deploy/runtime/servo_perception.h"
#include "deploy/runtime/sim_goal.h"

using namespace wm;
using namespace wm::deploy;

int main(int argc, char** argv) {
  int warmup = 20, iters = 200, frames = 40, threads = 2;
  const int code =
      bench::Args(
          "bench_servo",
          "usage: bench_servo [--iters 200] [--frames 40] [--threads 2]\n"
          "Times the runtime's control cycle at paper sizes: the model part (adapter on the new frame,\n"
          "encoder over the ring buffer of 11 keyframes, error head, policy; ServoController::update) over\n"
          "--iters cycles, and the perception part (oriented-gradient backbone on the 640x480 frame, causal\n"
          "tracking, channel map; TrackerPerception::process) over --frames simulated frames of an arm\n"
          "moving toward its goal (rendered beforehand, not timed). Prints a Markdown table and a JSON "
          "line.\n"
          "Compare the model part against ../shared/anchors/run_torch_anchor.sh --skip encoder stage1 "
          "stage2.\n")
          .integer("--iters", iters, 1)
          .integer("--frames", frames, 2)
          .integer("--threads", threads, 1)
          .parse(argc, argv);
  if (code >= 0) return code;
  omp_set_num_threads(threads);

  // A paper-size model with random weights and an oriented-gradient channel map.
  const std::string path = (std::filesystem::temp_directory_path() / "bench_servo_model.wmvs").string();
  bench::write_random_model_file(path);
  const FrozenModel model(path);

  // Model part.
  ServoController controller(model, GainConfig{}, 0.2);
  Rng rng(4);
  std::vector<float> goal(size_t(model.input_floats())), input(goal.size());
  for (float& v : goal) v = float(rng.normal());
  for (float& v : input) v = float(rng.normal());
  controller.start(goal.data());
  JointVector q{0.1, 0.5, 0.2, 1.0, 0.9, -0.1, 0.5};
  double t = 0, adapter = 0, encoder = 0, policy = 0;
  int n_split = 0;
  const bench::Timing model_t = bench::time_it(
      [&] {
        t += 0.2;
        q[0] += 0.001;
        const PolicyUpdate& u = controller.update(input.data(), q, t);
        adapter += u.adapter_ms, encoder += u.encoder_ms, policy += u.policy_ms, ++n_split;
      },
      warmup, iters);

  // Measured after the model part, so its buffer does not push the model out of memory before the timing.
  // The memory bound of the model part: reading the model's weight bytes (its file size) once, every thread
  // summing its share of a buffer too large for the cache. Best of 30.
  const size_t weight_floats = size_t(std::filesystem::file_size(path) / sizeof(float));
  std::vector<float> weights_copy(weight_floats, 1.0f);
  auto read_ms = [&](int n_threads) {
    double best = 1e30;
    for (int rep = 0; rep < 30; ++rep) {
      const double t0 = bench::now_ms();
      float total = 0;
#pragma omp parallel for num_threads(n_threads) reduction(+ : total) schedule(static)
      for (int64_t c = 0; c < int64_t(weight_floats / 1024); ++c) {
        // 16 independent lanes: a vector add per 64 bytes, no reduction chain to wait on.
        const float* w = weights_copy.data() + size_t(c) * 1024;
        float lanes[16] = {};
        for (int i = 0; i < 1024; i += 16)
#pragma omp simd
          for (int l = 0; l < 16; ++l) lanes[l] += w[i + l];
        for (float v : lanes) total += v;
      }
      best = std::min(best, bench::now_ms() - t0);
      if (total < 0) std::printf("!");  // keeps the loop
    }
    return best;
  };
  const double read_1 = read_ms(1), read_n = read_ms(threads);

  // Perception part on frames of the simulated rig.
  SimRig rig(bench::bench_rig_config(), bench::kBenchGoalQ);
  const GoalImage g = render_sim_goal(rig, bench::kBenchGoalQ, model.info(), 1);
  const std::vector<cv::Mat> rendered = bench::render_approach(rig, frames);
  TrackerPerception perception(model, g.rgb, g.mask);
  std::vector<double> per_frame;
  int reliable = 0;
  for (int k = 0; k < frames; ++k) {
    const double t0 = bench::now_ms();
    reliable += perception.process(rendered[size_t(k)], input.data());
    per_frame.push_back(bench::now_ms() - t0);
  }
  std::vector<double> sorted(per_frame.begin() + 1, per_frame.end());  // frame 0 is the full association
  std::sort(sorted.begin(), sorted.end());
  const double perc_med = sorted[sorted.size() / 2], perc_max = sorted.back();

  std::printf("| part | median ms | min ms | max ms |\n|---|---:|---:|---:|\n");
  std::printf("| model: adapter + encoder + error head + policy (paper sizes) | %.3f | %.3f | %.3f |\n",
              model_t.median_ms, model_t.min_ms, model_t.max_ms);
  std::printf(
      "| · adapter (mean) | %.3f | | |\n| · encoder + error head (mean) | %.3f | | |\n| · policy (mean) | "
      "%.3f | | |\n",
      adapter / n_split, encoder / n_split, policy / n_split);
  std::printf("| perception: backbone + tracking + channel map (frames 2..%d) | %.2f | %.2f | %.2f |\n",
              frames, perc_med, sorted.front(), perc_max);
  std::printf("| perception: first frame (full association) | %.2f | | |\n", per_frame.front());
  std::printf("| whole cycle without the camera (medians) | %.2f | | |\n", perc_med + model_t.median_ms);
  std::printf(
      "| bound: reading the %.1f MB of weights once, 1 thread / %d threads (best of 30) | %.3f / %.3f | | "
      "|\n",
      double(weight_floats) * 4 / 1e6, threads, read_1, read_n);
  std::printf("\nreliable estimates: %d of %d frames; threads %d\n", reliable, frames, threads);
  std::printf(
      "{\"model_ms\": %.4f, \"perception_ms\": %.3f, \"first_frame_ms\": %.2f, \"cycle_ms\": %.3f, "
      "\"weight_read_ms_1\": %.3f, \"weight_read_ms\": %.3f, \"threads\": %d}\n",
      model_t.median_ms, perc_med, per_frame.front(), perc_med + model_t.median_ms, read_1, read_n, threads);
  return 0;
}
