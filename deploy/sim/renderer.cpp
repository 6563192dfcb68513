#include "deploy/sim/renderer.h"

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <opencv2/aruco.hpp>
#include <opencv2/imgproc.hpp>

#include "core/rng.h"

namespace wm::deploy {

namespace {

using Vec3 = Eigen::Vector3f;

constexpr float kInf = 1e30f;
constexpr float kBoardWhite = 0.85f, kTagBlack = 0.05f, kBoardBack = 0.45f;
const Vec3 kSilicone{0.92f, 0.62f, 0.52f};

uint64_t mix64(uint64_t z) {
  z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
  z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
  return z ^ (z >> 31);
}

// 65536 standard normal samples drawn once; per-pixel noise indexes it with a counter hash, which is
// far cheaper than Box-Muller per sample and independent of the thread schedule.
const std::vector<float>& normal_table() {
  static const std::vector<float> table = [] {
    std::vector<float> t(65536);
    Rng rng(0x6e6f697365ULL);
    for (float& x : t) x = float(rng.normal());
    return t;
  }();
  return table;
}

// Smooth value noise on an integer lattice (for the procedural background), in [0, 1].
float lattice(int64_t x, int64_t y, uint64_t seed) {
  return float(mix64(seed ^ (uint64_t(x) * 0x9e3779b97f4a7c15ULL) ^ (uint64_t(y) * 0xc2b2ae3d27d4eb4fULL)) >>
               40) *
         (1.0f / 16777216.0f);
}
float value_noise(float x, float y, uint64_t seed) {
  float fx = std::floor(x), fy = std::floor(y);
  int64_t ix = int64_t(fx), iy = int64_t(fy);
  float tx = x - fx, ty = y - fy;
  tx = tx * tx * (3 - 2 * tx), ty = ty * ty * (3 - 2 * ty);
  float a = lattice(ix, iy, seed), b = lattice(ix + 1, iy, seed);
  float c = lattice(ix, iy + 1, seed), d = lattice(ix + 1, iy + 1, seed);
  return (a + (b - a) * tx) + ((c + (d - c) * tx) - (a + (b - a) * tx)) * ty;
}
float fbm(float x, float y, uint64_t seed) {
  float s = 0, amp = 0.5f, norm = 0;
  for (int o = 0; o < 5; ++o) {
    s += amp * value_noise(x, y, seed + uint64_t(o) * 7919);
    norm += amp;
    x *= 2.03f, y *= 2.03f, amp *= 0.5f;
  }
  return s / norm;
}

cv::Mat make_background(const SceneConfig& c) {
  const int W = c.intrinsics.width, H = c.intrinsics.height;
  cv::Mat bg(H, W, CV_32FC3);
  if (c.background == "dark") {
    for (int v = 0; v < H; ++v)
      for (int u = 0; u < W; ++u) {
        float g = 0.05f + 0.02f * float(v) / float(H);
        bg.at<cv::Vec3f>(v, u) = {g, g, g * 1.1f};
      }
    return bg;
  }
  // A wall (tinted fbm noise, soft rectangular posters, a striped banner) above a table (wood grain).
  Rng rng(c.background_seed * 0x2545f4914f6cdd1dULL + 17);
  const uint64_t nseed = rng.next_u64();
  Vec3 wall(float(rng.uniform(0.45, 0.7)), float(rng.uniform(0.45, 0.7)), float(rng.uniform(0.45, 0.7)));
  Vec3 wood(float(rng.uniform(0.45, 0.6)), float(rng.uniform(0.3, 0.4)), float(rng.uniform(0.15, 0.25)));
  const float table_row = float(H) * float(rng.uniform(0.68, 0.8));
  struct Patch {
    float u0, v0, u1, v1;
    Vec3 col;
    bool stripes;
    float freq, angle;
  };
  std::vector<Patch> patches;
  for (int i = 0; i < 28; ++i) {
    Patch p;
    float w = float(rng.uniform(0.03, 0.2)) * W, h = float(rng.uniform(0.03, 0.2)) * H;
    p.u0 = float(rng.uniform(-0.05, 1.0)) * W, p.v0 = float(rng.uniform(-0.05, 0.95)) * table_row;
    p.u1 = p.u0 + w, p.v1 = p.v0 + h;
    p.col =
        Vec3(float(rng.uniform(0.05, 0.95)), float(rng.uniform(0.05, 0.95)), float(rng.uniform(0.05, 0.95)));
    p.stripes = rng.uniform() < 0.35;
    p.freq = float(rng.uniform(0.08, 0.4)), p.angle = float(rng.uniform(0, 3.14159));
    patches.push_back(p);
  }
#pragma omp parallel for schedule(static)
  for (int v = 0; v < H; ++v)
    for (int u = 0; u < W; ++u) {
      float x = float(u), y = float(v);
      Vec3 col = Vec3::Zero();
      if (y >= table_row) {
        float grain = 0.5f + 0.5f * std::sin(0.09f * x + 6.0f * fbm(x * 0.01f, y * 0.05f, nseed + 1));
        col = wood * (0.75f + 0.4f * grain);
      } else {
        float n = fbm(x * 0.02f, y * 0.02f, nseed);
        col = wall * (0.7f + 0.6f * n);
        for (const Patch& p : patches) {
          if (x < p.u0 || x >= p.u1 || y < p.v0 || y >= p.v1) continue;
          Vec3 pc = p.col * (0.8f + 0.4f * fbm(x * 0.08f, y * 0.08f, nseed + 2));
          if (p.stripes) {
            float s = std::cos(p.angle) * x + std::sin(p.angle) * y;
            pc *= std::sin(p.freq * s) > 0 ? 1.0f : 0.35f;
          }
          col = pc;
        }
      }
      for (int k = 0; k < 3; ++k) col[k] = std::clamp(col[k], 0.0f, 1.0f);
      bg.at<cv::Vec3f>(v, u) = {col[0], col[1], col[2]};
    }
  return bg;
}

// Nearest positive hit of a unit ray from the origin with a capsule; kInf when missed
// (Inigo Quilez's ray-capsule intersection).
float hit_capsule(const Vec3& d, const Vec3& pa, const Vec3& pb, float r) {
  Vec3 ba = pb - pa, oa = -pa;
  float baba = ba.dot(ba), bard = ba.dot(d), baoa = ba.dot(oa), rdoa = d.dot(oa), oaoa = oa.dot(oa);
  float a = baba - bard * bard, b = baba * rdoa - baoa * bard, c = baba * oaoa - baoa * baoa - r * r * baba;
  float h = b * b - a * c;
  if (h < 0) return kInf;
  if (a > 1e-12f) {
    float t = (-b - std::sqrt(h)) / a;
    float y = baoa + t * bard;
    if (y > 0 && y < baba) return t > 0 ? t : kInf;
  }
  // Caps: the sphere at the nearer end.
  float y = baoa + ((a > 1e-12f) ? (-b - std::sqrt(h)) / a : 0.0f) * bard;
  Vec3 oc = (y <= 0) ? oa : Vec3(-pb);
  float bb = d.dot(oc), cc = oc.dot(oc) - r * r, hh = bb * bb - cc;
  if (hh <= 0) return kInf;
  float t = -bb - std::sqrt(hh);
  return t > 0 ? t : kInf;
}

Vec3 capsule_normal(const Vec3& p, const Vec3& a, const Vec3& b) {
  Vec3 ba = b - a, pa = p - a;
  float h = std::clamp(pa.dot(ba) / std::max(ba.dot(ba), 1e-20f), 0.0f, 1.0f);
  return (pa - h * ba).normalized();
}

float hit_sphere(const Vec3& d, const Vec3& c, float r, float* far_t = nullptr) {
  float b = d.dot(c), h = b * b - (c.dot(c) - r * r);
  if (h < 0) return kInf;
  float s = std::sqrt(h);
  if (far_t) *far_t = b + s;
  return b - s > 0 ? b - s : kInf;
}

enum class Kind { kCapsule, kBoard, kHemisphere, kBall };

struct Object {
  explicit Object(Kind k) : kind(k) {}
  Kind kind;
  bool is_target = false;
  Vec3 a = Vec3::Zero(), b = Vec3::Zero();                          // capsule ends / centre
  Vec3 ex = Vec3::UnitX(), ey = Vec3::UnitY(), ez = Vec3::UnitZ();  // target axes, camera frame
  float r = 0, hw = 0, hh = 0;
  Vec3 color = Vec3::Ones();
  int u0 = 0, u1 = -1, v0 = 0, v1 = -1;  // inclusive pixel bounding box
};

// Conservative pixel box of a sphere (camera frame); the full image when it reaches behind the camera.
void bound(Object& o, const Vec3& c, float R, const Intrinsics& in) {
  o.u0 = 0, o.v0 = 0, o.u1 = in.width - 1, o.v1 = in.height - 1;
  float zn = c.z() - R, zf = c.z() + R;
  if (zf <= 1e-4f) {
    o.u1 = -1;  // entirely behind: empty
    return;
  }
  if (zn <= 1e-3f) return;
  auto lo = [&](float x) { return std::min(x / zn, x / zf); };
  auto hi = [&](float x) { return std::max(x / zn, x / zf); };
  o.u0 = std::max(o.u0, int(std::floor(in.cx + in.fx * lo(c.x() - R))) - 1);
  o.u1 = std::min(o.u1, int(std::ceil(in.cx + in.fx * hi(c.x() + R))) + 1);
  o.v0 = std::max(o.v0, int(std::floor(in.cy + in.fy * lo(c.y() - R))) - 1);
  o.v1 = std::min(o.v1, int(std::ceil(in.cy + in.fy * hi(c.y() + R))) + 1);
}

}  // namespace

Renderer::Renderer(const SceneConfig& config) : cfg_(config) {
  base_T_cam_ = cfg_.camera_pose();
  cam_T_base_ = base_T_cam_.inverse();
  background_ = make_background(cfg_);
  const Intrinsics& in = cfg_.intrinsics;
  xn_.resize(in.width), yn_.resize(in.height);
  for (int u = 0; u < in.width; ++u) xn_[u] = float((u - in.cx) / in.fx);
  for (int v = 0; v < in.height; ++v) yn_[v] = float((v - in.cy) / in.fy);
  // Tag bitmap: 8 cells (6 data + black border), plus one white quiet-zone cell each side.
  constexpr int kCellPx = 16;
  cv::Mat marker;
  cv::aruco::drawMarker(cv::aruco::getPredefinedDictionary(cv::aruco::DICT_APRILTAG_36h11), 0, 8 * kCellPx,
                        marker, 1);
  cv::Mat tex(10 * kCellPx, 10 * kCellPx, CV_8U, cv::Scalar(255));
  marker.copyTo(tex(cv::Rect(kCellPx, kCellPx, 8 * kCellPx, 8 * kCellPx)));
  tex.convertTo(tag_texture_, CV_32F, (kBoardWhite - kTagBlack) / 255.0, kTagBlack);
  tex_extent_ = cfg_.tag_size / 8.0 * 5.0;
  normal_table();
}

RenderOutput Renderer::render(const SceneState& state, uint64_t frame_seed) const {
  const Intrinsics& in = cfg_.intrinsics;
  const int W = in.width, H = in.height;
  RenderOutput out;
  cv::Mat frame = background_.clone();
  out.depth = cv::Mat::zeros(H, W, CV_32F);
  out.target_mask = cv::Mat::zeros(H, W, CV_8U);

  // Scene in the camera frame.
  std::vector<Object> objs;
  auto to_cam = [&](const Eigen::Vector3d& p) -> Vec3 { return (cam_T_base_ * p).cast<float>(); };
  for (const Capsule& c : state.links) {
    Object o(Kind::kCapsule);
    o.a = to_cam(c.a), o.b = to_cam(c.b), o.r = float(c.radius), o.color = c.color;
    bound(o, 0.5f * (o.a + o.b), 0.5f * (o.b - o.a).norm() + o.r, in);
    objs.push_back(o);
  }
  const Pose cam_T_target = cam_T_base_ * state.target_pose;
  {
    Object o(Kind::kBoard);
    o.is_target = true;
    Eigen::Matrix3f R = cam_T_target.linear().cast<float>();
    o.a = cam_T_target.translation().cast<float>();
    o.ex = R.col(0), o.ey = R.col(1), o.ez = R.col(2);
    float R0 = 0;
    if (cfg_.target == "board") {
      o.hw = float(cfg_.board_width / 2), o.hh = float(cfg_.board_height / 2);
      R0 = std::hypot(o.hw, o.hh);
    } else if (cfg_.target == "hemisphere") {
      o.kind = Kind::kHemisphere, o.r = float(cfg_.hemisphere_radius), o.color = kSilicone;
      R0 = o.r;
    } else {
      o.kind = Kind::kCapsule, o.r = float(cfg_.capsule_radius), o.color = kSilicone;
      Vec3 half = o.ex * float(cfg_.capsule_length / 2);
      o.b = o.a + half, o.a = o.a - half;
      R0 = float(cfg_.capsule_length / 2) + o.r;
    }
    bound(o, o.kind == Kind::kCapsule ? Vec3(0.5f * (o.a + o.b)) : o.a, R0, in);
    objs.push_back(o);
  }
  if (cfg_.distractor_enabled) {
    Object o(Kind::kBall);
    float D = float(cfg_.distractor_distance), r = float(cfg_.distractor_size / 2);
    float X = D * float(std::max(in.cx, W - in.cx) / in.fx) + 2 * r;  // sweep from off-screen to off-screen
    float x = float(std::fmod(cfg_.distractor_speed * state.time + X, 2.0 * X));
    if (x < 0) x += 2 * X;
    o.a = Vec3(x - X, -0.25f * D * float(in.cy / in.fy), D), o.r = r;
    float spin = float(1.7 * state.time);
    o.ex = Vec3(std::cos(spin), 0, std::sin(spin)), o.ey = Vec3(0, 1, 0), o.ez = o.ex.cross(o.ey);
    bound(o, o.a, r, in);
    objs.push_back(o);
  }

  // Tag ground truth.
  if (cfg_.target == "board") {
    const double s = cfg_.tag_size / 2;
    const Eigen::Vector3d obj[4] = {{-s, s, 0}, {s, s, 0}, {s, -s, 0}, {-s, -s, 0}};
    bool ok = (cam_T_target.linear().col(2)).dot(cam_T_target.translation()) < 0;
    for (int i = 0; i < 4; ++i) {
      Eigen::Vector3d p = cam_T_target * obj[i];
      if (p.z() <= 1e-6) {
        ok = false;
        continue;
      }
      double u = in.fx * p.x() / p.z() + in.cx, v = in.fy * p.y() / p.z() + in.cy;
      out.tag_corners[i] = {u, v};
      ok = ok && u >= 0 && u <= W - 1 && v >= 0 && v <= H - 1;
    }
    out.tag_in_view = ok;
  }

  const Vec3 L = (cam_T_base_.linear() * cfg_.light_dir).cast<float>();
  const float ambient = float(cfg_.ambient), intensity = float(cfg_.light_intensity);
  auto shade = [&](const Vec3& n) { return ambient + intensity * std::max(0.0f, -n.dot(L)); };
  const int N = tag_texture_.cols;
  const float ext = float(tex_extent_);
  const bool printed = cfg_.board_print == "textured";
  const float quiet = ext + 0.01f;  // the print keeps 1 cm of white around the tag's own border
  auto board_albedo = [&](float x, float y) {
    if (std::abs(x) >= ext || std::abs(y) >= ext) {
      if (!printed || std::max(std::abs(x), std::abs(y)) < quiet) return kBoardWhite;
      return kBoardWhite * (0.25f + 0.75f * fbm(x * 40.0f, y * 40.0f, 0x5eed));
    }
    float cu = (x + ext) / (2 * ext) * N - 0.5f, cv = (ext - y) / (2 * ext) * N - 0.5f;
    cu = std::clamp(cu, 0.0f, N - 1.0f), cv = std::clamp(cv, 0.0f, N - 1.0f);
    int iu = std::min(int(cu), N - 2), iv = std::min(int(cv), N - 2);
    float fu = cu - iu, fv = cv - iv;
    const float* r0 = tag_texture_.ptr<float>(iv) + iu;
    const float* r1 = tag_texture_.ptr<float>(iv + 1) + iu;
    return (r0[0] * (1 - fu) + r0[1] * fu) * (1 - fv) + (r1[0] * (1 - fu) + r1[1] * fu) * fv;
  };

  int vmin = H, vmax = -1;
  for (const Object& o : objs)
    if (o.u1 >= o.u0 && o.v1 >= o.v0) vmin = std::min(vmin, o.v0), vmax = std::max(vmax, o.v1);

#pragma omp parallel for schedule(dynamic, 4)
  for (int v = vmin; v <= vmax; ++v) {
    int ulo = W, uhi = -1;
    for (const Object& o : objs)
      if (v >= o.v0 && v <= o.v1 && o.u1 >= o.u0) ulo = std::min(ulo, o.u0), uhi = std::max(uhi, o.u1);
    cv::Vec3f* rgb = frame.ptr<cv::Vec3f>(v);
    float* depth = out.depth.ptr<float>(v);
    uint8_t* mask = out.target_mask.ptr<uint8_t>(v);
    for (int u = ulo; u <= uhi; ++u) {
      Vec3 dz(xn_[u], yn_[v], 1.0f);  // ray with unit depth
      const float inv = 1.0f / dz.norm();
      const Vec3 d = dz * inv;
      float best = kInf;
      int bi = -1;
      for (int i = 0; i < int(objs.size()); ++i) {
        const Object& o = objs[i];
        if (u < o.u0 || u > o.u1 || v < o.v0 || v > o.v1) continue;
        float t = kInf;
        switch (o.kind) {
          case Kind::kCapsule:
            t = hit_capsule(d, o.a, o.b, o.r);
            break;
          case Kind::kBoard: {
            float den = o.ez.dot(d);
            if (std::abs(den) < 1e-9f) break;
            float tt = o.ez.dot(o.a) / den;
            if (tt <= 0) break;
            Vec3 q = tt * d - o.a;
            if (std::abs(q.dot(o.ex)) <= o.hw && std::abs(q.dot(o.ey)) <= o.hh) t = tt;
            break;
          }
          case Kind::kHemisphere: {
            float tf, tn = hit_sphere(d, o.a, o.r, &tf);
            if (tn < kInf && (tn * d - o.a).dot(o.ez) >= 0) t = tn;
            float den = o.ez.dot(d);
            if (std::abs(den) > 1e-9f) {
              float td = o.ez.dot(o.a) / den;
              if (td > 0 && td < t && (td * d - o.a).squaredNorm() <= o.r * o.r) t = td;
            }
            break;
          }
          case Kind::kBall:
            t = hit_sphere(d, o.a, o.r);
            break;
        }
        if (t < best) best = t, bi = i;
      }
      if (bi < 0) continue;
      const Object& o = objs[bi];
      const Vec3 p = best * d;
      Vec3 col = Vec3::Zero();
      switch (o.kind) {
        case Kind::kCapsule:
          col = o.color * shade(capsule_normal(p, o.a, o.b));
          break;
        case Kind::kBoard: {
          const bool front = o.ez.dot(d) < 0;
          Vec3 n = front ? o.ez : Vec3(-o.ez);
          float alb = kBoardBack;
          if (front) {
            Vec3 q = p - o.a;
            float x = q.dot(o.ex), y = q.dot(o.ey);
            const float margin = 0.01f * p.z();  // a few pixels beyond the tag texture
            if (std::abs(x) < ext + margin && std::abs(y) < ext + margin) {
              // 3×3 supersampling of the tag: exact plane hits at sub-pixel offsets.
              float acc = 0;
              const float nd = o.ez.dot(o.a);
              for (int sy = -1; sy <= 1; ++sy)
                for (int sx = -1; sx <= 1; ++sx) {
                  Vec3 ds(float(xn_[u] + sx / (3.0 * in.fx)), float(yn_[v] + sy / (3.0 * in.fy)), 1.0f);
                  Vec3 qs = (nd / o.ez.dot(ds)) * ds - o.a;
                  acc += board_albedo(qs.dot(o.ex), qs.dot(o.ey));
                }
              alb = acc * (1.0f / 9.0f);
            } else {
              alb = board_albedo(x, y);
            }
          }
          col = Vec3::Constant(alb * shade(n));
          break;
        }
        case Kind::kHemisphere: {
          Vec3 q = p - o.a;
          Vec3 n = (q.dot(o.ez) < 1e-5f * o.r && q.norm() < o.r * 0.999f) ? Vec3(-o.ez) : Vec3(q / o.r);
          col = o.color * shade(n);
          break;
        }
        case Kind::kBall: {
          Vec3 n = (p - o.a) / o.r;
          float lon = std::atan2(n.dot(o.ez), n.dot(o.ex)), lat = std::asin(std::clamp(n.y(), -1.0f, 1.0f));
          bool c1 = std::sin(6 * lon) > 0, c2 = std::sin(8 * lat) > 0;
          Vec3 alb = (c1 != c2) ? Vec3(0.9f, 0.75f, 0.1f) : Vec3(0.1f, 0.2f, 0.6f);
          col = alb * shade(n);
          break;
        }
      }
      rgb[u] = {col[0], col[1], col[2]};
      depth[u] = p.z();
      if (o.is_target) mask[u] = 255;
    }
  }

  // Exposure, optional separable Gaussian blur (clamped border), noise, quantization. The blur is done
  // here rather than with cv::GaussianBlur so that OpenCV's own thread pool does not fight OpenMP.
  Rng rng(frame_seed ^ 0x5eed5eed5eedULL);
  const float gain = float(rng.uniform(1 - cfg_.exposure_jitter, 1 + cfg_.exposure_jitter)) * 255.0f;
  const float sigma = float(cfg_.noise_sigma);
  const uint64_t nseed = rng.next_u64();
  const float* table = normal_table().data();
  std::vector<float> kernel{1.0f};
  if (cfg_.blur_sigma > 0) {
    const int radius = std::max(1, int(std::ceil(3 * cfg_.blur_sigma)));
    kernel.assign(2 * radius + 1, 0.0f);
    double sum = 0;
    for (int i = -radius; i <= radius; ++i)
      sum += std::exp(-0.5 * i * i / (cfg_.blur_sigma * cfg_.blur_sigma));
    for (int i = -radius; i <= radius; ++i)
      kernel[i + radius] = float(std::exp(-0.5 * i * i / (cfg_.blur_sigma * cfg_.blur_sigma)) / sum);
  }
  const int R = int(kernel.size()) / 2;
  cv::Mat hblur;
  if (R > 0) {
    hblur.create(H, W, CV_32FC3);
#pragma omp parallel for schedule(static)
    for (int v = 0; v < H; ++v) {
      const float* src = frame.ptr<float>(v);
      float* dst = hblur.ptr<float>(v);
      for (int u = 0; u < W; ++u) {
        float acc[3] = {0, 0, 0};
        for (int i = -R; i <= R; ++i) {
          const float* p = src + 3 * std::clamp(u + i, 0, W - 1);
          const float w = kernel[i + R];
          acc[0] += w * p[0], acc[1] += w * p[1], acc[2] += w * p[2];
        }
        dst[3 * u] = acc[0], dst[3 * u + 1] = acc[1], dst[3 * u + 2] = acc[2];
      }
    }
  } else {
    hblur = frame;
  }
  out.rgb.create(H, W, CV_8UC3);
#pragma omp parallel
  {
    std::vector<float> row(3 * size_t(W));
#pragma omp for schedule(static)
    for (int v = 0; v < H; ++v) {
      std::fill(row.begin(), row.end(), 0.0f);
      for (int i = -R; i <= R; ++i) {
        const float* src = hblur.ptr<float>(std::clamp(v + i, 0, H - 1));
        const float w = kernel[i + R];
        for (int j = 0; j < 3 * W; ++j) row[j] += w * src[j];
      }
      uint8_t* dst = out.rgb.ptr<uint8_t>(v);
      for (int u = 0; u < W; ++u) {
        uint64_t h =
            sigma > 0 ? mix64(nseed + (uint64_t(v) * uint64_t(W) + uint64_t(u)) * 0x9e3779b97f4a7c15ULL) : 0;
        for (int k = 0; k < 3; ++k) {
          float x = row[3 * u + k] * gain;
          if (sigma > 0) x += sigma * table[(h >> (16 * k)) & 0xffff];
          dst[3 * u + k] = uint8_t(std::clamp(std::lrint(x), 0L, 255L));
        }
      }
    }
  }
  return out;
}

}  // namespace wm::deploy
