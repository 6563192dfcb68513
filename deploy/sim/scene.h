#pragma once
// Scene description of the simulated eye-to-hand rig: configuration (read strictly from JSON) and the
// per-frame dynamic state (arm link capsules, target pose, time) that the Renderer draws.
//
// Frames: the robot base frame is the world frame. The camera follows the OpenCV convention (x right,
// y down, z forward). The target frame (base←target = SceneState::target_pose) has its origin at the
// board centre; the board lies in its local x-y plane, x along the 0.297 m side, y along the 0.210 m
// side, the printed face (with the tag) toward local +z. The tag (AprilTag 36h11 ID 0, black-border side
// `tag_size`) is printed upright in that frame: its bitmap's top row lies toward local +y, its left
// column toward local −x. Hence its corners, in the order OpenCV aruco reports them (TL, TR, BR, BL of
// the marker bitmap; image TL/TR/BR/BL when the board faces the camera upright, i.e. board +z toward the
// camera and +y toward image up), are in the target frame
//   TL (−s/2, +s/2, 0), TR (+s/2, +s/2, 0), BR (+s/2, −s/2, 0), BL (−s/2, −s/2, 0),
// the same object points TagDetector hands to solvePnP, so camera_T_tag == camera_T_target.
// Hemisphere and capsule targets sit at target_pose too: the hemisphere's dome bulges toward local +z
// from a flat base disc in the x-y plane; the capsule's axis runs along local x, centred at the origin.
#include <cstdint>
#include <string>
#include <vector>

#include <Eigen/Core>

#include "core/config.h"
#include "deploy/types.h"

namespace wm::deploy {

struct SceneConfig {
  // Camera: intrinsics and its fixed pose in the base frame (position, the point it looks at, up hint).
  Intrinsics intrinsics;
  Eigen::Vector3d cam_position{1.85, 0.0, 0.55}, cam_look_at{0.45, 0.0, 0.45}, cam_up{0.0, 0.0, 1.0};

  // Background: "textured" (procedural wall, deterministic from background_seed) or "dark".
  std::string background = "textured";
  uint64_t background_seed = 1;

  // Lighting: radiance = albedo · (ambient + intensity · max(0, −n·light_dir)) · exposure gain, where
  // the gain is drawn per frame uniformly in [1 − exposure_jitter, 1 + exposure_jitter].
  double ambient = 0.45, light_intensity = 0.6, exposure_jitter = 0.05;
  Eigen::Vector3d light_dir{-0.6, 0.2, -0.75};  // direction the light travels, base frame (normalized)

  // Sensor: Gaussian noise σ in 8-bit units, optional Gaussian blur σ in pixels (0 = off).
  double noise_sigma = 2.0, blur_sigma = 0.6;

  // Distractor: a textured ball sweeping across the background (camera frame, depth
  // distractor_distance), position a deterministic function of SceneState::time.
  bool distractor_enabled = false;
  double distractor_size = 0.15;  // diameter, m
  double distractor_speed = 0.3;  // m/s, lateral
  double distractor_distance = 2.6;

  // Target.
  std::string target = "board";  // "board", "hemisphere", "capsule"
  double board_width = 0.297, board_height = 0.210, tag_size = 0.066125;
  // What is printed on the board around the tag's white quiet zone: "plain" (white, the default: the
  // datasets and the default trial set) or "textured" (a grey value-noise print, the kind of printed board a
  // dense-descriptor method such as ViT-VS needs to find correspondences on).
  std::string board_print = "plain";
  double hemisphere_radius = 0.04;
  double capsule_radius = 0.01, capsule_length = 0.07;  // silicone-finger-like: length between cap centres

  // base←camera (OpenCV camera axes) from position / look_at / up.
  Pose camera_pose() const;
};

// Reads every scene key (all optional, defaults above) and calls finish() on each object it opens.
// Layout: {"camera": {fx, fy, cx, cy, width, height, position, look_at, up},
//          "background": {type, seed}, "lighting": {ambient, direction, intensity, exposure_jitter},
//          "sensor": {noise_sigma, blur_sigma}, "distractor": {enabled, size, speed, distance},
//          "target": {type, board_width, board_height, tag_size, board_print, hemisphere_radius,
//                     capsule_radius, capsule_length}}
// Throws ConfigError naming the key on unknown keys, wrong types and impossible values.
SceneConfig parse_scene_config(ConfigReader& reader);

// An arm link (or any dynamic occluder): the set of points within `radius` of segment a–b, base frame.
struct Capsule {
  Eigen::Vector3d a, b;
  double radius = 0.04;
  Eigen::Vector3f color{0.7f, 0.7f, 0.72f};  // linear albedo in [0, 1], RGB
};

struct SceneState {
  std::vector<Capsule> links;
  Pose target_pose = Pose::Identity();  // base←target, see the frame convention above
  double time = 0;                      // s; drives the distractor
};

}  // namespace wm::deploy
