// Renderer throughput on the default scene (textured background, board target, 7 arm-link capsules,
// default noise and blur): prints a Markdown table of median ms/frame and frames/s per thread count.
// Optionally also times the evaluator's TagDetector on the rendered frames.
//
//   bench_render [--frames N] [--threads 1,2] [--distractor] [--detect]
#include <omp.h>

#include <cstdio>
#include <cstring>
#include <string>
#include <vector>

#include "bench_common.h"
#include "deploy/sim/renderer.h"
#include "deploy/tag_detector.h"

using namespace wm::deploy;

namespace {

std::string usage_text() {
  return "usage: bench_render [--frames N] [--threads 1,2] [--distractor] [--detect]\n"
         "  --frames N     frames timed per thread count (default 200)\n"
         "  --threads L    comma-separated OpenMP thread counts (default 1,2)\n"
         "  --distractor   enable the moving distractor ball\n"
         "  --detect       also time TagDetector::detect on the rendered frames\n";
}

// A plausible arm pose: links from the base up to the board held ~0.45 m in front of the robot.
SceneState default_state(const Renderer& r, double t) {
  SceneState s;
  s.time = t;
  const Eigen::Vector3d pts[8] = {{0, 0, 0},         {0, 0, 0.24},       {0.05, 0.02, 0.45},
                                  {0.2, 0.03, 0.6},  {0.32, 0.02, 0.58}, {0.4, 0.0, 0.52},
                                  {0.44, 0.0, 0.47}, {0.47, 0.0, 0.45}};
  const double radius[7] = {0.07, 0.06, 0.055, 0.05, 0.045, 0.04, 0.035};
  for (int i = 0; i < 7; ++i)
    s.links.push_back({pts[i], pts[i + 1], radius[i], Eigen::Vector3f(0.8f, 0.8f, 0.82f)});
  // Board facing the camera, slightly tilted, 5 cm in front of the flange.
  Eigen::Matrix3d facing;
  facing << 1, 0, 0, 0, -1, 0, 0, 0, -1;
  Pose cam_T_board = Pose::Identity();
  cam_T_board.linear() =
      facing * Eigen::AngleAxisd(0.3, Eigen::Vector3d(1, 1, 0).normalized()).toRotationMatrix();
  s.target_pose = r.camera_pose() * cam_T_board;
  s.target_pose.translation() = Eigen::Vector3d(0.52, 0.0, 0.45);
  return s;
}

}  // namespace

int main(int argc, char** argv) {
  int frames = 200;
  std::vector<int> threads = {1, 2};
  bool distractor = false, detect = false;
  const int code = wm::bench::Args("bench_render", usage_text())
                       .integer("--frames", frames, 1)
                       .integers("--threads", threads)
                       .flag("--distractor", distractor)
                       .flag("--detect", detect)
                       .parse(argc, argv);
  if (code >= 0) return code;
  wm::ConfigReader reader = wm::ConfigReader::from_string(
      distractor ? R"({"distractor": {"enabled": true}})" : "{}", "bench_render");
  SceneConfig cfg = parse_scene_config(reader);
  Renderer renderer(cfg);
  TagDetector detector(cfg.intrinsics, cfg.tag_size);
  std::printf("Default scene %dx%d, 7 link capsules, board target%s, %d frames per row\n\n",
              cfg.intrinsics.width, cfg.intrinsics.height, distractor ? ", distractor" : "", frames);
  std::printf("| threads | render ms/frame (median) | min | frames/s |%s\n",
              detect ? " detect ms/frame |" : "");
  std::printf("|---|---|---|---|%s\n", detect ? "---|" : "");
  for (int nt : threads) {
    omp_set_num_threads(nt);
    uint64_t seed = 0;
    RenderOutput last;
    auto t = wm::bench::time_it(
        [&] {
          SceneState s = default_state(renderer, 0.01 * double(seed));
          last = renderer.render(s, seed++);
        },
        5, frames);
    std::string det;
    if (detect) {
      int hits = 0;
      auto td = wm::bench::time_it([&] { hits += detector.detect(last.rgb).has_value(); }, 2, 20);
      char buf[64];
      std::snprintf(buf, sizeof buf, " %.2f (%s) |", td.median_ms, hits ? "found" : "not found");
      det = buf;
    }
    std::printf("| %d | %.2f | %.2f | %.0f |%s\n", nt, t.median_ms, t.min_ms, 1000.0 / t.median_ms,
                det.c_str());
  }
  return 0;
}
