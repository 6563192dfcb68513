#!/usr/bin/env bash
# The WM-VS pipeline on the simulated rig, shared by scripts/demo.sh (quick) and scripts/paper.sh (paper
# scale): collect → label → Stage 1 → Stage 2 → evaluation on the held-out split → export → closed-loop
# trials. Each step leaves a marker in the run folder when it finishes, so a rerun skips finished steps and
# resumes an interrupted one (the tools' own --resume).
#   pipeline.sh RUN_DIR COLLECT_CONFIG CONFIG_DIR EVAL_CONFIG [METHOD ...]
# METHOD: an ablation (no_future_alignment, no_error_guidance, bc_only) trained and exported beside the full
# model, or a baseline of SPEC §9 (moment_vs, ibvs, vit_vs, vsnet; vsnet is trained on the run's raw
# dataset first). Every method runs the same trials; with more than one, one Table II merges them.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
run=$1 collect=$2 configs=$3 eval=$4
shift 4
extra_methods=("$@")
wmvs=${WMVS_BUILD_DIR:-build}/train/wmvs
mkdir -p "$run"
log="$run/pipeline.log"

step() {  # step NAME PARTIAL_OUTPUT COMMAND... (the command gets --resume when PARTIAL_OUTPUT exists)
  local name=$1 partial=$2
  shift 2
  if [ -e "$run/.done.$name" ]; then
    echo "== $name: done already"
    return
  fi
  local extra=()
  if [ -n "$partial" ] && [ -e "$partial" ]; then extra=(--resume); fi
  echo "== $name ($(date +%H:%M:%S))"
  local t0=$SECONDS
  "$@" "${extra[@]}" 2>&1 | tee -a "$log"
  echo "== $name: $((SECONDS - t0)) s" | tee -a "$log"
  touch "$run/.done.$name"
}

features=$run/features.h5
step collect "$run/raw.h5" $wmvs collect --config "$collect" --out "$run/raw.h5"
step label "$features" $wmvs label --config configs/label/default.json --raw "$run/raw.h5" --out "$features"

train_pair() {  # train_pair STAGE1_NAME STAGE2_NAME
  local s1=$1 s2=$2
  step "train_$s1" "$run/$s1/checkpoint.safetensors" \
    $wmvs train --config "$configs/$s1.json" --features "$features" --out "$run/$s1"
  step "eval_$s1" "" $wmvs eval --config "$configs/$s1.json" --features "$features" --out "$run/$s1" --split test
  step "train_$s2" "$run/$s2/checkpoint.safetensors" \
    $wmvs train --config "$configs/$s2.json" --features "$features" --out "$run/$s2" \
    --world-model "$run/$s1/best.safetensors"
  step "eval_$s2" "" $wmvs eval --config "$configs/$s2.json" --features "$features" --out "$run/$s2" \
    --world-model "$run/$s1/best.safetensors" --split test
  step "export_$s2" "" $wmvs export --stage1 "$run/$s1/best.safetensors" --stage2 "$run/$s2/best.safetensors" \
    --features "$features" --out "$run/$s2.wmvs"
}

# The full model and each ablation: "stage2_<name>" trains on the Stage 1 world model its config names.
train_pair stage1 stage2
methods=("$run/stage2.wmvs=WM-VS")
baselines=()
for a in "${extra_methods[@]}"; do
  case $a in
    no_future_alignment) train_pair stage1_no_future_alignment stage2_no_future_alignment
      methods+=("$run/stage2_no_future_alignment.wmvs=w/o future-error alignment") ;;
    no_error_guidance) train_pair stage1_no_error_supervision stage2_no_error_guidance
      methods+=("$run/stage2_no_error_guidance.wmvs=w/o error guidance") ;;
    bc_only) train_pair stage1 stage2_bc_only
      methods+=("$run/stage2_bc_only.wmvs=BC-only") ;;
    moment_vs) baselines+=("moment_vs=Moment-VS") ;;
    ibvs) baselines+=("ibvs=IBVS (4 points)") ;;
    vit_vs) baselines+=("vit_vs=ViT-VS-E2H") ;;
    vsnet)
      step train_vsnet "$run/vsnet/checkpoint.safetensors" $wmvs train-vsnet --config configs/baselines/vsnet.json --raw "$run/raw.h5" \
        --out "$run/vsnet"
      baselines+=("vsnet_servo=VSNet-E2H") ;;
    *) echo "pipeline.sh: unknown method '$a'" >&2; exit 2 ;;
  esac
done

reports=()
for m in "${methods[@]}"; do
  model=${m%%=*} name=${m#*=}
  out="$run/trials/$(basename "$model" .wmvs)"
  step "trials_$(basename "$model" .wmvs)" "" $wmvs trials --config "$eval" --model "$model" --method "$name" --out "$out"
  reports+=("$out/report.json")
done
for b in "${baselines[@]}"; do
  config=${b%%=*} name=${b#*=}
  weights=()
  if [ "$config" = vsnet_servo ]; then weights=(--weights "$run/vsnet/vsnet.safetensors"); fi
  out="$run/trials/$config"
  step "trials_$config" "" $wmvs trials --config "$eval" --baseline "configs/baselines/$config.json" \
    "${weights[@]}" --method "$name" --out "$out"
  reports+=("$out/report.json")
done
if [ ${#reports[@]} -gt 1 ]; then
  $wmvs trials-table --out "$run/trials/table.md" "${reports[@]}"
  table=$run/trials/table.md
else
  table=${reports[0]%/report.json}/report.md
fi
echo
cat "$table"
echo
echo "Report: $table; per-trial logs and figures under $run/trials/."
