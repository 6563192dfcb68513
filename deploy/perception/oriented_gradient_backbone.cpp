#include "deploy/perception/oriented_gradient_backbone.h"

#include <algorithm>

#include <cmath>
#include <sstream>
#include <stdexcept>

#include <opencv2/imgproc.hpp>

#include "core/parallel.h"

namespace wm::deploy {
namespace {

constexpr int kHistCells = 4, kBins = 8;  // 4×4 histogram cells per descriptor, 8 angle bins
constexpr double kTwoPi = 2.0 * M_PI;
// Descriptors are computed at this frame width (aspect kept): enough for the tag's bits (about 5 px each at
// a 0.6 m viewing distance) and 4× fewer pixels to filter than 640×480.
constexpr int kWorkWidth = 320;

constexpr int kMaxChannels = 32;

// atan2 mapped to [0, 2π), max error about 1e-4 rad: a minimax polynomial for atan on [0, 1] and octant
// folding. (libm's atan2 was a tenth of the descriptor's time.)
inline float fast_angle(float y, float x) {
  const float ax = std::abs(x), ay = std::abs(y);
  const float mx = std::max(ax, ay), mn = std::min(ax, ay);
  const float t = mx > 0 ? mn / mx : 0.f, t2 = t * t;
  float a = ((-0.0464964749f * t2 + 0.15931422f) * t2 - 0.327622764f) * t2 * t + t;
  if (ay > ax) a = float(M_PI / 2) - a;
  if (x < 0) a = float(M_PI) - a;
  if (y < 0) a = float(kTwoPi) - a;
  return a >= float(kTwoPi) ? 0.f : a;
}

// Bilinear read of all B interleaved channels of a CV_32FC(B) map at (x, y), borders clamped.
inline void sample(const cv::Mat& m, int B, float x, float y, float* out) {
  x = std::clamp(x, 0.f, float(m.cols - 1));
  y = std::clamp(y, 0.f, float(m.rows - 1));
  const int x0 = std::min(int(x), m.cols - 2), y0 = std::min(int(y), m.rows - 2);
  const float fx = x - float(x0), fy = y - float(y0);
  const float w00 = (1 - fx) * (1 - fy), w01 = fx * (1 - fy), w10 = (1 - fx) * fy, w11 = fx * fy;
  const float* a = m.ptr<float>(y0) + size_t(x0) * size_t(B);
  const float* b = m.ptr<float>(y0 + 1) + size_t(x0) * size_t(B);
#pragma omp simd
  for (int k = 0; k < B; ++k) out[k] = w00 * a[k] + w01 * a[k + B] + w10 * b[k] + w11 * b[k + B];
}

// 2×2 average pooling of a CV_32FC(B) map (cv::resize INTER_AREA has no fast path for 16 channels).
void pool2(const cv::Mat& in, cv::Mat& out) {
  const int B = in.channels(), w = in.cols / 2, h = in.rows / 2;
  out.create(h, w, in.type());
  for (int y = 0; y < h; ++y) {
    const float* a = in.ptr<float>(2 * y);
    const float* b = in.ptr<float>(2 * y + 1);
    float* o = out.ptr<float>(y);
    for (int x = 0; x < w; ++x) {
      const float *a0 = a + size_t(2 * x) * size_t(B), *b0 = b + size_t(2 * x) * size_t(B);
#pragma omp simd
      for (int k = 0; k < B; ++k)
        o[size_t(x) * size_t(B) + size_t(k)] = 0.25f * (a0[k] + a0[k + B] + b0[k] + b0[k + B]);
    }
  }
}

}  // namespace

OrientedGradientBackbone::OrientedGradientBackbone(OrientedGradientOptions options) : opt_(options) {
  if (!(opt_.cell > 0) || !(opt_.orientation_sigma > 0) || opt_.orientation_channels < 8 ||
      opt_.orientation_channels > kMaxChannels || !(opt_.clip > 0 && opt_.clip <= 1) ||
      !(opt_.orientation_weight >= 0 && opt_.orientation_weight < 1) || opt_.orientation_harmonics.empty() ||
      std::any_of(opt_.orientation_harmonics.begin(), opt_.orientation_harmonics.end(),
                  [](int k) { return k < 1 || k > 8; }))
    throw std::invalid_argument(
        "oriented_gradients: cell and orientation_sigma must be > 0, "
        "orientation_channels in [8, 32], clip in (0, 1], orientation_weight in [0, 1), "
        "orientation_harmonics from 1..8, not empty");
}

std::string OrientedGradientBackbone::identity() const {
  std::ostringstream s;
  s << "oriented_gradients_v1(cell=" << opt_.cell << ",orientation_sigma=" << opt_.orientation_sigma
    << ",channels=" << opt_.orientation_channels << ",clip=" << opt_.clip;
  if (opt_.orientation_weight > 0) {
    s << ",orientation_weight=" << opt_.orientation_weight;
    if (opt_.orientation_harmonics != std::vector<int>{1}) {
      s << ",harmonics=";
      for (size_t i = 0; i < opt_.orientation_harmonics.size(); ++i)
        s << (i ? "/" : "") << opt_.orientation_harmonics[i];
    }
  }
  s << ")";
  return s.str();
}

void OrientedGradientBackbone::describe(const nn::RgbView& rgb, float* out) {
  if (!rgb.data || rgb.width < 64 || rgb.height < 48 || rgb.row_stride < 3 * int64_t(rgb.width))
    throw std::invalid_argument("oriented_gradients: need an RGB frame of at least 64×48, got " +
                                std::to_string(rgb.width) + "×" + std::to_string(rgb.height));
  const cv::Mat frame(rgb.height, rgb.width, CV_8UC3, const_cast<uint8_t*>(rgb.data), size_t(rgb.row_stride));
  const double scale = double(kWorkWidth) / rgb.width;  // frame px → work px
  const int work_h = std::max(16, int(std::lround(rgb.height * scale)));
  cv::cvtColor(frame, gray_, cv::COLOR_RGB2GRAY);
  cv::resize(gray_, small_, cv::Size(kWorkWidth, work_h), 0, 0, cv::INTER_AREA);
  small_.convertTo(small_, CV_32F, 1.0 / 255.0);
  cv::Sobel(small_, gx_, CV_32F, 1, 0, 3);
  cv::Sobel(small_, gy_, CV_32F, 0, 1, 3);

  // Orientation channels: each pixel's gradient magnitude split linearly between its two nearest of B
  // angle bins (angle in image coordinates, y down, so an in-plane rotation of the content by θ adds θ).
  const int B = opt_.orientation_channels;
  channels_.create(small_.size(), CV_32FC(B));
  for (int y = 0; y < small_.rows; ++y) {
    const float* gx = gx_.ptr<float>(y);
    const float* gy = gy_.ptr<float>(y);
    float* row = channels_.ptr<float>(y);
    std::fill(row, row + size_t(small_.cols) * size_t(B), 0.f);
    for (int x = 0; x < small_.cols; ++x) {
      const float m = std::sqrt(gx[x] * gx[x] + gy[x] * gy[x]);
      if (m <= 0) continue;
      const float f = fast_angle(gy[x], gx[x]) * float(B / kTwoPi);
      const int b0 = std::min(int(f), B - 1), b1 = (b0 + 1) % B;
      const float w1 = f - float(b0);
      row[size_t(x) * size_t(B) + size_t(b0)] += (1 - w1) * m;
      row[size_t(x) * size_t(B) + size_t(b1)] += w1 * m;
    }
  }
  // Pool the channels 2× (area) before blurring: 4× fewer pixels under a kernel half as long. Everything
  // below works in pooled pixels.
  pool2(channels_, pooled_);
  const double pool = double(pooled_.cols) / small_.cols;
  const double cell = opt_.cell * scale * pool * (rgb.width / 640.0);  // histogram cell spacing, pooled px
  cv::GaussianBlur(pooled_, blurred_, cv::Size(0, 0), 0.6 * cell, 0.6 * cell, cv::BORDER_REPLICATE);

  const int G = nn::kBackboneGrid, D = dim();
  const double sigma_o = opt_.orientation_sigma * scale * pool * (rgb.width / 640.0);
  const double cell_w = double(blurred_.cols) / G, cell_h = double(blurred_.rows) / G;
  // Fixed sampling lattices and their Gaussian weights.
  float orient_w[25], desc_w[kHistCells * kHistCells];
  for (int i = -2; i <= 2; ++i)
    for (int j = -2; j <= 2; ++j)
      orient_w[(i + 2) * 5 + j + 2] =
          float(std::exp(-(i * i + j * j) * cell * cell / (2 * sigma_o * sigma_o)));
  for (int i = 0; i < kHistCells; ++i)
    for (int j = 0; j < kHistCells; ++j) {
      const double ox = (j - 1.5) * cell, oy = (i - 1.5) * cell;
      desc_w[i * kHistCells + j] = float(std::exp(-(ox * ox + oy * oy) / (2 * (2 * cell) * (2 * cell))));
    }
  parallel_for(G * G, int64_t(G) * G * 4000, [&](int64_t begin, int64_t end) {
    float hist[kMaxChannels], sampled[kMaxChannels], bin_w[kBins * kMaxChannels];
    for (int64_t idx = begin; idx < end; ++idx) {
      const int gy = int(idx / G), gx = int(idx % G);
      const float cx = float((gx + 0.5) * cell_w - 0.5), cy = float((gy + 0.5) * cell_h - 0.5);
      // Dominant orientation: Gaussian-weighted channel energy on a 5×5 lattice around the centre.
      std::fill(hist, hist + B, 0.f);
      for (int i = -2; i <= 2; ++i)
        for (int j = -2; j <= 2; ++j) {
          sample(blurred_, B, cx + float(j * cell), cy + float(i * cell), sampled);
          const float w = orient_w[(i + 2) * 5 + j + 2];
          for (int b = 0; b < B; ++b) hist[b] += w * sampled[b];
        }
      int peak = 0;
      for (int b = 1; b < B; ++b)
        if (hist[b] > hist[peak]) peak = b;
      const float hl = hist[(peak + B - 1) % B], hc = hist[peak], hr = hist[(peak + 1) % B];
      const float denom = hl - 2 * hc + hr;
      const float offset = denom < 0 ? 0.5f * (hl - hr) / denom : 0.f;
      const double phi = (peak + offset) * kTwoPi / B;
      const float c = float(std::cos(phi)), s = float(std::sin(phi));
      // Output bin k covers angles φ + k·45° ± 45° (triangular): weights over the B channels, fixed by φ.
      const double per_bin = double(B) / kBins;
      for (int k = 0; k < kBins; ++k) {
        const double centre = phi / kTwoPi * B + k * per_bin;  // in [0, 2B)
        for (int b = 0; b < B; ++b) {
          double dist = std::abs(double(b) - centre);
          if (dist >= B) dist -= B;
          dist = std::min(dist, B - dist);
          bin_w[k * B + b] = float(std::max(0.0, 1.0 - dist / per_bin));
        }
      }
      float* d = out + idx * D;
      for (int i = 0; i < kHistCells; ++i)
        for (int j = 0; j < kHistCells; ++j) {
          const float ox = float((j - 1.5) * cell), oy = float((i - 1.5) * cell);
          sample(blurred_, B, cx + c * ox - s * oy, cy + s * ox + c * oy, sampled);
          const float w = desc_w[i * kHistCells + j];
          for (int k = 0; k < kBins; ++k) {
            float acc = 0;
            for (int b = 0; b < B; ++b) acc += bin_w[k * B + b] * sampled[b];
            d[(i * kHistCells + j) * kBins + k] = w * acc;
          }
        }
      // SIFT normalization: unit length, clip dominant entries, unit length again.
      const int H = kHistCells * kHistCells * kBins;
      for (int pass = 0; pass < 2; ++pass) {
        double n2 = 0;
        for (int k = 0; k < H; ++k) n2 += double(d[k]) * d[k];
        float inv = n2 > 1e-20 ? float(1.0 / std::sqrt(n2)) : 0.f;
        for (int k = 0; k < H; ++k) d[k] = pass == 0 ? std::min(d[k] * inv, float(opt_.clip)) : d[k] * inv;
      }
      if (D > H) {
        const size_t n = opt_.orientation_harmonics.size();
        const float w = float(opt_.orientation_weight), keep = float(std::sqrt(1.0 - double(w) * w));
        const float wk = w / float(std::sqrt(double(n)));
        for (int k = 0; k < H; ++k) d[k] *= keep;
        for (size_t h = 0; h < n; ++h) {
          const int k = opt_.orientation_harmonics[h];
          d[H + 2 * h] = k == 1 ? wk * c : wk * float(std::cos(k * phi));
          d[H + 2 * h + 1] = k == 1 ? wk * s : wk * float(std::sin(k * phi));
        }
      }
    }
  });
}

}  // namespace wm::deploy
