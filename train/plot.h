#pragma once
// Line plots as PNG (OpenCV drawing): training curves and evaluation figures.
#include <string>
#include <vector>

namespace wm::train {

struct Series {
  std::string name;
  std::vector<double> x, y;
};

struct PlotOptions {
  std::string title, x_label, y_label;
  bool log_y = false;
  int width = 900, height = 540;
};

// Writes the plot atomically (temporary file, then rename). Non-finite points are skipped; series with an
// empty name get no legend entry.
void write_line_plot(const std::string& path, const std::vector<Series>& series, const PlotOptions& options);

// The training curves of a run directory's metrics.jsonl: per-epoch training loss and validation
// objective (log scale), plus the step losses smoothed. Returns false when the file has no epoch yet.
bool plot_training_curves(const std::string& metrics_path, const std::string& png_path,
                          const std::string& title);

// Writes text atomically next to its final path.
void write_text_atomic(const std::string& path, const std::string& text);

}  // namespace wm::train
