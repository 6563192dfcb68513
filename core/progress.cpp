#include "core/progress.h"

#include <unistd.h>

#include <cstdio>

namespace wm {

std::string format_duration(double s) {
  if (!(s >= 0) || s > 1e8) return "--";
  char buf[32];
  int h = int(s / 3600), m = int(s / 60) % 60, sec = int(s) % 60;
  if (h > 0)
    std::snprintf(buf, sizeof buf, "%dh%02dm", h, m);
  else if (m > 0)
    std::snprintf(buf, sizeof buf, "%dm%02ds", m, sec);
  else
    std::snprintf(buf, sizeof buf, "%.1fs", s);
  return buf;
}

Progress::Progress(std::string label, int64_t total, std::string unit)
    : label_(std::move(label)),
      unit_(std::move(unit)),
      total_(total),
      tty_(isatty(fileno(stderr))),
      start_(std::chrono::steady_clock::now()),
      last_print_(start_) {}

void Progress::update(int64_t done, const std::string& note) {
  auto now = std::chrono::steady_clock::now();
  if (start_done_ < 0) start_done_ = done > 0 ? done - 1 : 0;  // resumed work counts from where it started
  double elapsed = std::chrono::duration<double>(now - start_).count();
  bool last = done >= total_;
  if (!tty_ && !last && std::chrono::duration<double>(now - last_print_).count() < 5.0) return;
  last_print_ = now;
  double rate = elapsed > 0 ? double(done - start_done_) / elapsed : 0;
  double eta = rate > 0 ? double(total_ - done) / rate : -1;
  std::fprintf(stderr, "%s%s %lld/%lld (%.0f%%)  %.2f %s/s  elapsed %s  ETA %s%s%s%s", tty_ ? "\r\033[K" : "",
               label_.c_str(), (long long)done, (long long)total_, total_ ? 100.0 * done / total_ : 100.0,
               rate, unit_.c_str(), format_duration(elapsed).c_str(), format_duration(eta).c_str(),
               note.empty() ? "" : "  ", note.c_str(), tty_ ? "" : "\n");
  std::fflush(stderr);
}

void Progress::finish(const std::string& note) {
  double elapsed = std::chrono::duration<double>(std::chrono::steady_clock::now() - start_).count();
  std::fprintf(stderr, "%s%s done in %s%s%s\n", tty_ ? "\r\033[K" : "", label_.c_str(),
               format_duration(elapsed).c_str(), note.empty() ? "" : "  ", note.c_str());
}

}  // namespace wm
