#pragma once
// Running the `wmvs` tool from a test as a user would: its exit code and everything it printed.
#include <sys/wait.h>

#include <cstdlib>
#include <fstream>
#include <iterator>
#include <string>

namespace wm::testing {

// `env` is prepended to the command line ("VAR=value "); output is captured in `capture_path`.
inline std::string run_cli(const std::string& args, int* code, const std::string& capture_path,
                           const std::string& env = "") {
  const int rc =
      std::system((env + std::string(WMVS_CLI) + " " + args + " > " + capture_path + " 2>&1").c_str());
  *code = WIFEXITED(rc) ? WEXITSTATUS(rc) : WIFSIGNALED(rc) ? 128 + WTERMSIG(rc) : -1;
  std::ifstream in(capture_path);
  return std::string(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
}

inline std::string read_file(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
}

}  // namespace wm::testing
