#pragma once
// Shared helpers for the benchmark executables: timing, CPU accounting, the command line.
#include <omp.h>
#include <sys/resource.h>

#include <algorithm>
#include <charconv>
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

// The benchmarks' command line: `--name value` options and flags, each bound to a variable. An integer
// must parse entirely and be at least its minimum; an unknown option or a missing or bad value is an error
// naming it (parse returns 2); --help or -h prints the usage text (parse returns 0). parse returns -1 when
// the benchmark should run.
class Args {
 public:
  Args(std::string program, std::string usage) : program_(std::move(program)), usage_(std::move(usage)) {}

  template <class Int>
  Args& integer(const std::string& name, Int& target, Int min = 0) {
    options_.push_back({name, true, "an integer ≥ " + std::to_string(min), [&target, min](const char* v) {
                          Int x{};
                          if (!parse_integer(v, x) || x < min) return false;
                          target = x;
                          return true;
                        }});
    return *this;
  }
  // A comma-separated list such as 16,64; every entry ≥ min.
  Args& integers(const std::string& name, std::vector<int>& target, int min = 1) {
    options_.push_back({name, true, "a list of integers ≥ " + std::to_string(min) + " such as 1,2",
                        [&target, min](const char* v) {
                          std::vector<int> out;
                          const std::string text(v);
                          for (size_t pos = 0; pos <= text.size();) {
                            size_t end = text.find(',', pos);
                            if (end == std::string::npos) end = text.size();
                            int x = 0;
                            if (!parse_integer(text.substr(pos, end - pos).c_str(), x) || x < min)
                              return false;
                            out.push_back(x);
                            pos = end + 1;
                          }
                          target = out;
                          return true;
                        }});
    return *this;
  }
  // Any text, or one of `choices` when they are given.
  Args& text(const std::string& name, std::string& target, std::vector<std::string> choices = {}) {
    std::string expect = choices.empty() ? "a value" : "one of";
    for (size_t i = 0; i < choices.size(); ++i) expect += (i ? ", " : " ") + choices[i];
    options_.push_back({name, true, expect, [&target, choices](const char* v) {
                          if (!choices.empty() &&
                              std::find(choices.begin(), choices.end(), v) == choices.end())
                            return false;
                          target = v;
                          return true;
                        }});
    return *this;
  }
  Args& flag(const std::string& name, bool& target) {
    options_.push_back({name, false, "", [&target](const char*) { return target = true; }});
    return *this;
  }

  int parse(int argc, char** argv) const {
    for (int i = 1; i < argc; ++i) {
      const std::string a = argv[i];
      if (a == "--help" || a == "-h") {
        std::printf("%s", usage_.c_str());
        return 0;
      }
      const auto it =
          std::find_if(options_.begin(), options_.end(), [&](const Option& o) { return o.name == a; });
      if (it == options_.end()) {
        std::fprintf(stderr, "%s: unknown argument '%s' (see --help)\n", program_.c_str(), a.c_str());
        return 2;
      }
      if (!it->takes_value) {
        it->set(nullptr);
        continue;
      }
      if (i + 1 >= argc) {
        std::fprintf(stderr, "%s: %s needs %s\n", program_.c_str(), a.c_str(), it->expect.c_str());
        return 2;
      }
      const char* v = argv[++i];
      if (!it->set(v)) {
        std::fprintf(stderr, "%s: %s '%s': expected %s\n", program_.c_str(), a.c_str(), v,
                     it->expect.c_str());
        return 2;
      }
    }
    return -1;
  }

 private:
  struct Option {
    std::string name;
    bool takes_value;
    std::string expect;
    std::function<bool(const char*)> set;
  };
  template <class Int>
  static bool parse_integer(const char* s, Int& out) {
    const char* end = s + std::strlen(s);
    const auto r = std::from_chars(s, end, out);
    return r.ec == std::errc() && r.ptr == end && end != s;
  }
  std::string program_, usage_;
  std::vector<Option> options_;
};

}  // namespace wm::bench
