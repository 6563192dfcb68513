#pragma once
// Software renderer of the simulated eye-to-hand rig. Per pixel it casts the camera ray against the
// analytic scene (arm capsules, target, distractor ball) and keeps the nearest hit (a per-pixel
// z-buffer); the static background is precomputed once since the camera is fixed. The board's tag
// region is supersampled 3×3 with bilinear lookups of the real AprilTag 36h11 ID 0 bitmap
// (cv::aruco::drawMarker) so the tag edges are anti-aliased. Then: Lambert shading with ambient,
// per-frame exposure jitter, optional Gaussian blur, Gaussian sensor noise seeded by frame_seed.
// Deterministic: the same state and seed give bitwise the same images on any thread count.
#include <array>
#include <cstdint>
#include <vector>

#include <opencv2/core.hpp>

#include "deploy/sim/scene.h"

namespace wm::deploy {

struct RenderOutput {
  cv::Mat rgb;          // CV_8UC3, RGB order
  cv::Mat depth;        // CV_32F, camera-frame z in metres, 0 where no geometry (the background plate)
  cv::Mat target_mask;  // CV_8U, 255 where the target is the nearest surface (after occlusion)
  // Ground-truth projected tag corners (pixel centres at integer coordinates), TL, TR, BR, BL as
  // OpenCV aruco reports them; meaningful for the board target only.
  std::array<cv::Point2d, 4> tag_corners{};
  // Board target, all four corners inside the image and the printed face toward the camera; occlusion is
  // not considered (see target_mask).
  bool tag_in_view = false;
};

class Renderer {
 public:
  explicit Renderer(const SceneConfig& config);
  RenderOutput render(const SceneState& state, uint64_t frame_seed) const;

  const SceneConfig& config() const { return cfg_; }
  const Pose& camera_pose() const { return base_T_cam_; }  // base←camera

 private:
  SceneConfig cfg_;
  Pose base_T_cam_, cam_T_base_;
  cv::Mat background_;          // CV_32FC3 linear radiance before exposure, precomputed once
  cv::Mat tag_texture_;         // CV_32F albedo of the tag with its white quiet zone, row 0 toward +y
  double tex_extent_ = 0;       // board-frame half side covered by tag_texture_
  std::vector<float> xn_, yn_;  // normalized image coordinates of pixel columns / rows
};

}  // namespace wm::deploy
