#!/usr/bin/env bash
# The paper-scale run (run as root): the 1000-trajectory dataset, the paper configs, the full model, all
# three ablations and the four baselines of SPEC §9, 30 closed-loop trials each, one Table II. It takes as
# long as it takes (days on 2 cores: the paper configs train up to 5000 epochs with patience 200) and
# resumes where it stopped when rerun.
# Output: runs/paper/ (WMVS_PAPER_DIR overrides).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
"$root/scripts/install_deps.sh"
cmake -S . -B build -DCMAKE_BUILD_TYPE=Release >/dev/null
cmake --build build -j"$(nproc)" --target wmvs wmvs-servo
"$root/scripts/pipeline.sh" "${WMVS_PAPER_DIR:-runs/paper}" configs/collect/sim1000.json configs/paper \
  configs/eval/default.json no_future_alignment bc_only no_error_guidance moment_vs ibvs vit_vs vsnet
