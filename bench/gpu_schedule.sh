#!/usr/bin/env bash
# The paper's training schedule (stage 1: 30k iterations, stage 2: 10k) on generated scenes, on a CUDA machine:
# how far the demo profile's short CPU schedule is from it (issue "right answers", item 7).
#
#   bench/gpu_schedule.sh OUT_DIR --wheels DIR [--gsplat-so FILE] SCENE...
#
# Per scene: bench/gpu_run.sh --only parity with PARITY_ARGS="--scene SCENE --schedule paper" (every dvc.yaml
# command of the scene in a fresh root, the profile's stage-1/stage-2 schedule replaced by the paper's), then the
# run's metrics JSON copied to OUT_DIR/<scene>.paper.json and <scene>.paper.stage1.json. OUT_DIR also gets one
# log (gpu_schedule.log) and gsplat_cuda.so.gz after a compile. Compare with data/metrics/<scene>.json (CPU).
set -uo pipefail
[[ $# -ge 3 ]] || { sed -n '2,10p' "$0"; exit 2; }
OUT=$1; shift
ARGS=()
while [[ $# -gt 0 && $1 == --* ]]; do ARGS+=("$1" "$2"); shift 2; done
REPO=$(cd "$(dirname "$0")/.." && pwd)
mkdir -p "$OUT"; OUT=$(cd "$OUT" && pwd)
export GPU_RUN_WORK=${GPU_RUN_WORK:-/tmp/opengaff-gpu-run}
rc=0
for scene in "$@"; do
  rm -rf "$REPO/bench/out/parity/$scene"
  PARITY_ARGS="--scene $scene --schedule paper" bash "$REPO/bench/gpu_run.sh" "$GPU_RUN_WORK/out_$scene" \
    "${ARGS[@]}" --only parity >> "$OUT/gpu_schedule.log" 2>&1 || rc=1
  run=$(ls -d "$REPO"/bench/out/parity/"$scene"/run-* 2>/dev/null | head -1)
  for f in "$scene.json" "$scene.stage1.json"; do
    [[ -n $run && -f $run/data/metrics/$f ]] && cp "$run/data/metrics/$f" "$OUT/${f/.json/.paper.json}"
  done
  [[ -f $GPU_RUN_WORK/out_$scene/gsplat_cuda.so.gz && ! -f $OUT/gsplat_cuda.so.gz ]] && \
    cp "$GPU_RUN_WORK/out_$scene/gsplat_cuda.so.gz" "$OUT/"
  grep -h "parity:" "$GPU_RUN_WORK/out_$scene/gpu_run.log" >> "$OUT/gpu_schedule.log" 2>/dev/null
done
exit $rc
