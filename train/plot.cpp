#include "train/plot.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <stdexcept>

#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

namespace wm::train {

void write_text_atomic(const std::string& path, const std::string& text) {
  const std::string tmp = path + ".tmp";
  {
    std::ofstream out(tmp, std::ios::trunc | std::ios::binary);
    out << text;
    if (!out) throw std::runtime_error(tmp + ": cannot write");
  }
  std::filesystem::rename(tmp, path);
}

void write_line_plot(const std::string& path, const std::vector<Series>& series, const PlotOptions& o) {
  const cv::Scalar palette[] = {{180, 119, 31},  {14, 127, 255}, {44, 160, 44},   {40, 39, 214},
                                {189, 103, 148}, {75, 86, 140},  {194, 119, 227}, {127, 127, 127}};
  cv::Mat img(o.height, o.width, CV_8UC3, cv::Scalar(255, 255, 255));
  const int left = 80, right = 20, top = 40, bottom = 60;
  double x0 = INFINITY, x1 = -INFINITY, y0 = INFINITY, y1 = -INFINITY;
  auto ty = [&](double y) { return o.log_y ? std::log10(y) : y; };
  auto usable = [&](double x, double y) {
    return std::isfinite(x) && std::isfinite(y) && (!o.log_y || y > 0);
  };
  for (const Series& s : series)
    for (size_t i = 0; i < s.x.size() && i < s.y.size(); ++i)
      if (usable(s.x[i], s.y[i])) {
        x0 = std::min(x0, s.x[i]), x1 = std::max(x1, s.x[i]);
        y0 = std::min(y0, ty(s.y[i])), y1 = std::max(y1, ty(s.y[i]));
      }
  if (!(x1 >= x0)) x0 = 0, x1 = 1, y0 = 0, y1 = 1;
  if (x1 == x0) x1 = x0 + 1;
  if (y1 == y0) y1 = y0 + 1;
  const double pad = 0.05 * (y1 - y0);
  y0 -= pad, y1 += pad;
  const int w = o.width - left - right, h = o.height - top - bottom;
  auto px = [&](double x, double y) {
    return cv::Point(left + int(std::lround((x - x0) / (x1 - x0) * w)),
                     top + h - int(std::lround((ty(y) - y0) / (y1 - y0) * h)));
  };
  cv::rectangle(img, {left, top}, {left + w, top + h}, cv::Scalar(0, 0, 0), 1);
  const int font = cv::FONT_HERSHEY_SIMPLEX;
  for (int k = 0; k <= 4; ++k) {
    const double yv = y0 + (y1 - y0) * k / 4, xv = x0 + (x1 - x0) * k / 4;
    const int yp = top + h - h * k / 4, xp = left + w * k / 4;
    cv::line(img, {left, yp}, {left + w, yp}, cv::Scalar(225, 225, 225), 1);
    char buf[32];
    std::snprintf(buf, sizeof buf, "%.3g", o.log_y ? std::pow(10.0, yv) : yv);
    cv::putText(img, buf, {4, yp + 4}, font, 0.4, cv::Scalar(0, 0, 0), 1, cv::LINE_AA);
    std::snprintf(buf, sizeof buf, "%.4g", xv);
    cv::putText(img, buf, {xp - 12, top + h + 18}, font, 0.4, cv::Scalar(0, 0, 0), 1, cv::LINE_AA);
  }
  cv::putText(img, o.title, {left, 25}, font, 0.55, cv::Scalar(0, 0, 0), 1, cv::LINE_AA);
  cv::putText(img, o.x_label, {left + w / 2 - 30, o.height - 15}, font, 0.45, cv::Scalar(0, 0, 0), 1,
              cv::LINE_AA);
  cv::putText(img, o.y_label + (o.log_y ? " (log)" : ""), {4, top - 8}, font, 0.45, cv::Scalar(0, 0, 0), 1,
              cv::LINE_AA);
  for (size_t k = 0; k < series.size(); ++k) {
    const Series& s = series[k];
    const cv::Scalar color = palette[k % 8];
    bool have = false;
    cv::Point prev;
    for (size_t i = 0; i < s.x.size() && i < s.y.size(); ++i) {
      if (!usable(s.x[i], s.y[i])) continue;
      const cv::Point p = px(s.x[i], s.y[i]);
      if (have) cv::line(img, prev, p, color, 2, cv::LINE_AA);
      if (s.x.size() < 60) cv::circle(img, p, 2, color, cv::FILLED, cv::LINE_AA);
      prev = p, have = true;
    }
    if (s.name.empty()) continue;  // unnamed series (e.g. one curve per trial) get no legend entry
    const int ly = top + 18 + 18 * int(k);
    cv::line(img, {left + w - 310, ly - 4}, {left + w - 285, ly - 4}, color, 2, cv::LINE_AA);
    cv::putText(img, s.name, {left + w - 278, ly}, font, 0.42, cv::Scalar(0, 0, 0), 1, cv::LINE_AA);
  }
  std::vector<uchar> png;
  if (!cv::imencode(".png", img, png)) throw std::runtime_error(path + ": PNG encoding failed");
  write_text_atomic(path, std::string(png.begin(), png.end()));
}

bool plot_training_curves(const std::string& metrics_path, const std::string& png_path,
                          const std::string& title) {
  std::ifstream in(metrics_path);
  if (!in) return false;
  Series train{"training loss (epoch mean)", {}, {}}, val{"validation objective", {}, {}},
      next{"validation next-error MAE (sigma)", {}, {}};
  std::string line;
  while (std::getline(in, line)) {
    nlohmann::json j;
    try {
      j = nlohmann::json::parse(line);
    } catch (const nlohmann::json::exception&) {
      continue;
    }
    if (j.value("kind", "") != "epoch") continue;
    const double e = double(j.value("epoch", 0)) + 1;
    train.x.push_back(e), train.y.push_back(j.value("train_loss", NAN));
    val.x.push_back(e), val.y.push_back(j.value("val_objective", NAN));
    if (j.contains("val_next_error_mae"))
      next.x.push_back(e), next.y.push_back(j.value("val_next_error_mae", NAN));
  }
  if (train.x.empty()) return false;
  std::vector<Series> s = {train, val};
  if (!next.x.empty()) s.push_back(next);
  write_line_plot(png_path, s, {title, "epoch", "loss", true});
  return true;
}

}  // namespace wm::train
