#!/usr/bin/env bash
# The closed-loop comparison of the paper's Table II on the simulated default (run as root): the demo's
# dataset and quick configs, WM-VS and its three ablations, the four baselines of SPEC §9 (Moment-VS,
# 4-point IBVS, ViT-VS-E2H, VSNet-E2H trained on the same raw dataset), the 30 trials of
# configs/eval/default.json each, merged into one table. Resumable: a rerun skips finished steps, so it can
# extend a finished scripts/demo.sh run (WMVS_TABLE_DIR=runs/demo). Output: runs/table/ (WMVS_TABLE_DIR
# overrides), the table in runs/table/trials/table.md.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
t0=$SECONDS
"$root/scripts/install_deps.sh"
cmake -S . -B build -DCMAKE_BUILD_TYPE=Release >/dev/null
cmake --build build -j"$(nproc)" --target wmvs wmvs-servo
"$root/scripts/pipeline.sh" "${WMVS_TABLE_DIR:-runs/table}" configs/collect/default.json configs/quick \
  configs/eval/default.json no_future_alignment no_error_guidance bc_only moment_vs ibvs vit_vs vsnet
echo "table: $(((SECONDS - t0) / 60)) min $(((SECONDS - t0) % 60)) s"
