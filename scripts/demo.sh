#!/usr/bin/env bash
# The main job end to end on the simulated default, on a fresh Debian 12 machine (run as root): installs
# what is missing, builds, collects the default simulated dataset (150 trajectories), labels it, trains
# Stage 1 and Stage 2 with the quick configs, evaluates both on the held-out split, exports the runtime
# model, runs the 30-trial closed-loop evaluation with the runtime and prints the table. Rerunning skips
# finished steps. Output: runs/demo/ (WMVS_DEMO_DIR overrides).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
t0=$SECONDS
"$root/scripts/install_deps.sh"
cmake -S . -B build -DCMAKE_BUILD_TYPE=Release >/dev/null
cmake --build build -j"$(nproc)" --target wmvs wmvs-servo
"$root/scripts/pipeline.sh" "${WMVS_DEMO_DIR:-runs/demo}" configs/collect/default.json configs/quick \
  configs/eval/default.json
echo "demo: $(((SECONDS - t0) / 60)) min $(((SECONDS - t0) % 60)) s"
