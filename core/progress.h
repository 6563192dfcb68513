#pragma once
// A one-line progress report for long work: done/total, rate, elapsed and ETA, redrawn in place on a
// terminal and printed as plain lines (at most every few seconds) when stderr is a file or pipe.
#include <chrono>
#include <cstdint>
#include <string>

namespace wm {

class Progress {
 public:
  Progress(std::string label, int64_t total, std::string unit = "it");
  // Reports `done` items finished (absolute count) with an optional extra note.
  void update(int64_t done, const std::string& note = "");
  void finish(const std::string& note = "");

 private:
  std::string label_, unit_;
  int64_t total_, start_done_ = -1;
  bool tty_;
  std::chrono::steady_clock::time_point start_, last_print_;
};

std::string format_duration(double seconds);

}  // namespace wm
