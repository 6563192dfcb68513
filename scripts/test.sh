#!/usr/bin/env bash
# Installs what the build and the tests need (Debian 12, run as root), builds, and runs the test suite.
#   scripts/test.sh                 Release build in build/, then ctest
#   WMVS_SANITIZE=1 scripts/test.sh AddressSanitizer + UBSan build in build-asan/
#   BUILD_DIR=... scripts/test.sh   another build folder
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"

"$root/scripts/install_deps.sh"

jobs=$(nproc)
if [ "${WMVS_SANITIZE:-0}" = 1 ]; then
  build=${BUILD_DIR:-build-asan}
  cmake -S . -B "$build" -DCMAKE_BUILD_TYPE=RelWithDebInfo -DWMVS_SANITIZE=ON -DWMVS_BUILD_BENCHMARKS=OFF
else
  build=${BUILD_DIR:-build}
  cmake -S . -B "$build" -DCMAKE_BUILD_TYPE=Release
fi
cmake --build "$build" -j"$jobs"
cd "$build"
# Kernels are tested on the two threads a user has; one test process at a time keeps them honest.
OMP_NUM_THREADS=${OMP_NUM_THREADS:-2} ctest --output-on-failure --timeout 600
