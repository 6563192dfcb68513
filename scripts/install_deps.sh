#!/usr/bin/env bash
# Installs the Debian 12 packages the build, the tests and the demo need, when missing (run as root).
# Sourced or run by scripts/test.sh, scripts/demo.sh and scripts/paper.sh.
set -euo pipefail
packages=(g++ cmake make binutils libeigen3-dev nlohmann-json3-dev libgtest-dev libgmock-dev libopencv-dev
  python3 python3-numpy python3-torch python3-h5py libhdf5-dev libvisp-dev)
missing=()
for p in "${packages[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "installing: ${missing[*]}"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi
