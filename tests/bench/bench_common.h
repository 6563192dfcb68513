#pragma once
// Shared helpers for the benchmark executables: timing, CPU accounting, argument parsing.
#include <omp.h>
#include <sys/resource.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <functional>
#include <string>
#include <vector>

namespace wm::bench {

struct Timing {
  double median_ms, min_ms, max_ms;
  double user_s, sys_s;  // this process's CPU time during the timed loop (sys is mostly page faults)
};

inline double now_ms() {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now().time_since_epoch())
      .count();
}

inline void cpu_times(double& user, double& sys) {
  rusage ru;
  getrusage(RUSAGE_SELF, &ru);
  user = ru.ru_utime.tv_sec + ru.ru_utime.tv_usec * 1e-6;
  sys = ru.ru_stime.tv_sec + ru.ru_stime.tv_usec * 1e-6;
}

inline Timing time_it(const std::function<void()>& fn, int warmup, int iters) {
  for (int i = 0; i < warmup; ++i) fn();
  std::vector<double> ts;
  double u0, s0, u1, s1;
  cpu_times(u0, s0);
  for (int i = 0; i < iters; ++i) {
    double t0 = now_ms();
    fn();
    ts.push_back(now_ms() - t0);
  }
  cpu_times(u1, s1);
  std::sort(ts.begin(), ts.end());
  return {ts[ts.size() / 2], ts.front(), ts.back(), u1 - u0, s1 - s0};
}

inline std::vector<int> parse_int_list(const char* s) {
  std::vector<int> out;
  std::string str(s);
  size_t pos = 0;
  while (pos < str.size()) {
    size_t next = str.find(',', pos);
    if (next == std::string::npos) next = str.size();
    out.push_back(std::atoi(str.substr(pos, next - pos).c_str()));
    pos = next + 1;
  }
  return out;
}

}  // namespace wm::bench
