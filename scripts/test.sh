#!/usr/bin/env bash
# Installs what the build and the tests need (Debian 12, run as root), builds, and runs the test suite.
#   scripts/test.sh                 Release build in build/, then ctest
#   WMVS_SANITIZE=1 scripts/test.sh AddressSanitizer + UBSan build in build-asan/
#   BUILD_DIR=... scripts/test.sh   another build folder
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"

packages=(g++ cmake make libeigen3-dev nlohmann-json3-dev libgtest-dev libgmock-dev libopencv-dev
  python3 python3-numpy python3-torch python3-h5py libhdf5-dev)
missing=()
for p in "${packages[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "installing: ${missing[*]}"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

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
