#include "deploy/sim/scene.h"

#include <cmath>

namespace wm::deploy {

namespace {

Eigen::Vector3d vec3(ConfigReader& r, const std::string& key, const Eigen::Vector3d& fallback) {
  std::vector<double> v = r.numbers(key, 3, std::vector<double>{fallback.x(), fallback.y(), fallback.z()});
  for (double x : v)
    if (!std::isfinite(x)) r.fail(key, "components must be finite");
  return {v[0], v[1], v[2]};
}

}  // namespace

Pose SceneConfig::camera_pose() const {
  Eigen::Vector3d z = (cam_look_at - cam_position).normalized();
  Eigen::Vector3d x = z.cross(cam_up).normalized();  // image right
  Eigen::Vector3d y = z.cross(x);                    // image down
  Pose p = Pose::Identity();
  p.linear().col(0) = x;
  p.linear().col(1) = y;
  p.linear().col(2) = z;
  p.translation() = cam_position;
  return p;
}

SceneConfig parse_scene_config(ConfigReader& reader) {
  SceneConfig c;
  {
    ConfigReader r = reader.child("camera", true);
    Intrinsics& in = c.intrinsics;
    in.width = int(r.integer_in("width", 1, 8192, in.width));
    in.height = int(r.integer_in("height", 1, 8192, in.height));
    in.fx = r.number_in("fx", 1e-6, 1e6, in.fx);
    in.fy = r.number_in("fy", 1e-6, 1e6, in.fy);
    in.cx = r.number_in("cx", -1e5, 1e5, in.cx);
    in.cy = r.number_in("cy", -1e5, 1e5, in.cy);
    c.cam_position = vec3(r, "position", c.cam_position);
    c.cam_look_at = vec3(r, "look_at", c.cam_look_at);
    c.cam_up = vec3(r, "up", c.cam_up);
    Eigen::Vector3d z = c.cam_look_at - c.cam_position;
    if (z.norm() < 1e-6) r.fail("look_at", "coincides with 'position'");
    if (z.normalized().cross(c.cam_up).norm() < 1e-6)
      r.fail("up", "is zero or parallel to the viewing direction");
    r.finish();
  }
  {
    ConfigReader r = reader.child("background", true);
    c.background = r.choice("type", {"textured", "dark"}, c.background);
    c.background_seed = uint64_t(r.integer_in("seed", 0, INT64_MAX, int64_t(c.background_seed)));
    r.finish();
  }
  {
    ConfigReader r = reader.child("lighting", true);
    c.ambient = r.number_in("ambient", 0, 4, c.ambient);
    c.light_intensity = r.number_in("intensity", 0, 4, c.light_intensity);
    c.exposure_jitter = r.number_in("exposure_jitter", 0, 0.9, c.exposure_jitter);
    c.light_dir = vec3(r, "direction", c.light_dir);
    if (c.light_dir.norm() < 1e-9) r.fail("direction", "must be non-zero");
    c.light_dir.normalize();
    r.finish();
  }
  {
    ConfigReader r = reader.child("sensor", true);
    c.noise_sigma = r.number_in("noise_sigma", 0, 128, c.noise_sigma);
    c.blur_sigma = r.number_in("blur_sigma", 0, 20, c.blur_sigma);
    r.finish();
  }
  {
    ConfigReader r = reader.child("distractor", true);
    c.distractor_enabled = r.boolean("enabled", c.distractor_enabled);
    c.distractor_size = r.number_in("size", 1e-4, 10, c.distractor_size);
    c.distractor_speed = r.number_in("speed", -100, 100, c.distractor_speed);
    c.distractor_distance = r.number_in("distance", 0.05, 100, c.distractor_distance);
    r.finish();
  }
  {
    ConfigReader r = reader.child("target", true);
    c.target = r.choice("type", {"board", "hemisphere", "capsule"}, c.target);
    c.board_width = r.number_in("board_width", 1e-3, 10, c.board_width);
    c.board_height = r.number_in("board_height", 1e-3, 10, c.board_height);
    c.tag_size = r.number_in("tag_size", 1e-4, 10, c.tag_size);
    if (c.tag_size * 1.25 > std::min(c.board_width, c.board_height))
      r.fail("tag_size", "tag with its white border does not fit on the board");
    c.board_print = r.choice("board_print", {"plain", "textured"}, c.board_print);
    c.hemisphere_radius = r.number_in("hemisphere_radius", 1e-4, 10, c.hemisphere_radius);
    c.capsule_radius = r.number_in("capsule_radius", 1e-4, 10, c.capsule_radius);
    c.capsule_length = r.number_in("capsule_length", 0, 10, c.capsule_length);
    r.finish();
  }
  reader.finish();
  return c;
}

}  // namespace wm::deploy
