#!/usr/bin/env bash
# Run the GPU tests and every benchmark on a CUDA machine without internet; logs and JSON go to OUT_DIR.
#
#   bench/gpu_run.sh OUT_DIR [--wheels DIR] [--gsplat-so FILE] [--only LIST] [--commit SHA]
#                            [--step-timeout SEC] [--smoke]
#
#   --wheels DIR      wheels for what the machine lacks (pip download ... -d DIR on a machine with internet).
#                     Only wheels of distributions not installed already are installed, with --no-deps, into
#                     $WORK/site (prepended to PYTHONPATH): the machine's own Python is never modified.
#   --gsplat-so FILE  a prebuilt gsplat_cuda.so or .so.gz (this script leaves one in OUT_DIR after compiling).
#                     gsplat tries `from gsplat import csrc` before its JIT build, so the script serves that
#                     import from FILE through a copy of the gsplat package under $WORK/overlay. (A .so alone in
#                     TORCH_EXTENSIONS_DIR/gsplat_cuda/ does not work: torch's loader runs ninja there, which
#                     rebuilds all 30 objects because they are missing.) Without FILE, or if it fails to load,
#                     gsplat JIT-compiles (about 1 min with TORCH_CUDA_ARCH_LIST=9.0 and 16 jobs).
#   --only LIST       comma-separated subset of: tests,stage1,fused,query,preprocess,e2e,parity (default: all but
#                     parity, in that order; parity = bench/parity.py, the demo scene's dvc.yaml commands here
#                     vs the committed CPU metrics)
#   --commit SHA      recorded in the JSON when the tree has no .git (sets OPENGAFF_COMMIT)
#   --step-timeout S  stop any one step after S seconds (default: no limit)
#   --smoke           tiny sizes; without CUDA the gsplat step is skipped (a dry run on a CPU machine)
#
# Environment: WHEELS and GSPLAT_CUDA_SO (defaults of the two options), PYTHON (default python3), GPU_RUN_WORK
# (default /tmp/opengaff-gpu-run), TORCH_CUDA_ARCH_LIST (default: the GPU's capability), MAX_JOBS (default: nproc),
# TORCH_EXTENSIONS_DIR (default $WORK/torch_extensions); <BENCH>_ARGS (e.g. E2E_ARGS="--stages ''",
# STAGE1_ARGS="--profile 10"): extra arguments for one bench script.
# Writes only under OUT_DIR, $GPU_RUN_WORK and bench/out/; changes no GPU setting; needs no network.
# OUT_DIR gets gpu_run.log, pytest_gpu.log, one <bench>.json per bench run, gsplat_cuda.so.gz (after a compile).
set -uo pipefail

usage() { awk 'NR > 1 && !/^#/ {exit} NR > 1 {sub(/^# ?/, ""); print}' "$0"; exit 2; }
[[ $# -ge 1 && $1 != -* ]] || usage
OUT=$1; shift
WHEELS=${WHEELS:-}; GSPLAT_SO=${GSPLAT_CUDA_SO:-}; ONLY="tests,stage1,fused,query,preprocess,e2e"; SMOKE=""; STEP_TIMEOUT=0
while [[ $# -gt 0 ]]; do
  case $1 in
    --wheels) WHEELS=$2; shift 2 ;;
    --gsplat-so) GSPLAT_SO=$2; shift 2 ;;
    --only) ONLY=$2; shift 2 ;;
    --commit) export OPENGAFF_COMMIT=$2; shift 2 ;;
    --step-timeout) STEP_TIMEOUT=$2; shift 2 ;;
    --smoke) SMOKE=--smoke; shift ;;
    *) echo "gpu_run: unknown argument $1" >&2; usage ;;
  esac
done

abspath() { [[ -z $1 || $1 == /* ]] && echo "$1" || echo "$PWD/$1"; }
WHEELS=$(abspath "$WHEELS"); GSPLAT_SO=$(abspath "$GSPLAT_SO")
REPO=$(cd "$(dirname "$0")/.." && pwd)
PY=${PYTHON:-python3}
WORK=${GPU_RUN_WORK:-/tmp/opengaff-gpu-run}
mkdir -p "$OUT" "$WORK" || exit 1
OUT=$(cd "$OUT" && pwd)
exec > >(tee -a "$OUT/gpu_run.log") 2>&1
TEE_PID=$!
trap 'exec 1>&- 2>&-; wait $TEE_PID' EXIT  # the log is complete when the script returns
cd "$REPO" || exit 1
export PYTHONPATH="$REPO${PYTHONPATH:+:$PYTHONPATH}" HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 PYTHONUNBUFFERED=1 \
       OPENGAFF_PLAIN_PROGRESS=1 MPLCONFIGDIR="$WORK/mpl" DVC_NO_ANALYTICS=1
export TORCH_EXTENSIONS_DIR=${TORCH_EXTENSIONS_DIR:-$WORK/torch_extensions}
declare -a SUMMARY=()
FAILED=0

step() {  # step NAME CMD...: run, time and record one step; a failure is recorded, the run goes on
  local name=$1; shift
  local t0=$SECONDS rc
  echo; echo "=== $name: $*"
  if [[ $STEP_TIMEOUT -gt 0 ]]; then timeout "$STEP_TIMEOUT" "$@"; else "$@"; fi
  rc=$?
  SUMMARY+=("$(printf '%-12s rc=%-3s %5ss' "$name" "$rc" "$((SECONDS - t0))")")
  [[ $rc -eq 0 ]] || FAILED=1
  return $rc
}
wants() { [[ ",$ONLY," == *",$1,"* ]]; }

echo "=== gpu_run $(date -u +%FT%TZ) in $REPO -> $OUT (work $WORK, python $PY${SMOKE:+, smoke})"
uname -a
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader

# ---- 1. what the machine lacks, from the wheel folder
CHECK="import torch, torchvision, numpy, zarr, pycolmap, sklearn, cv2, open_clip, segment_anything, gsplat, pytest, \
pipeline.cli, pipeline.synth, pipeline.train.stage1, pipeline.train.stage2, pipeline.query.scores, pipeline.preprocess.encoders.sam, \
pipeline.preprocess.encoders.clip"
if ! "$PY" -c "$CHECK" 2>/dev/null; then
  if [[ -n $WHEELS ]]; then
    mapfile -t NEED < <("$PY" - "$WHEELS" <<'EOF'
import sys, re
from importlib import metadata
from pathlib import Path
for whl in sorted(Path(sys.argv[1]).glob("*.whl")):
    dist = re.sub(r"[-_.]+", "-", whl.name.split("-")[0]).lower()
    try:
        metadata.distribution(dist)          # installed already: keep the machine's
    except metadata.PackageNotFoundError:
        print(whl)
EOF
    )
    echo "installing ${#NEED[@]} wheel(s) the machine lacks into $WORK/site: ${NEED[*]##*/}"
    [[ ${#NEED[@]} -eq 0 ]] || "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
        --target "$WORK/site" "${NEED[@]}" || { echo "gpu_run: pip install failed"; exit 3; }
  fi
  [[ -d $WORK/site ]] && export PYTHONPATH="$WORK/site:$PYTHONPATH"
fi
"$PY" -c "$CHECK" || { echo "gpu_run: imports still fail (above); add the missing wheels to --wheels"; exit 3; }
"$PY" -c "import torch, sys; print('python', sys.version.split()[0], '| torch', torch.__version__, '| cuda', \
torch.version.cuda, '| device', torch.cuda.get_device_name() if torch.cuda.is_available() else 'none')"

# ---- 2. gsplat's CUDA extension: prebuilt, else compiled once
if "$PY" -c "import torch; assert torch.cuda.is_available()" 2>/dev/null; then
  if [[ -n $GSPLAT_SO ]]; then
    mkdir -p "$WORK/prebuilt" && rm -rf "$WORK/overlay" && mkdir -p "$WORK/overlay"
    if [[ $GSPLAT_SO == *.gz ]]; then gunzip -c "$GSPLAT_SO" > "$WORK/prebuilt/gsplat_cuda.so"
    else cp "$GSPLAT_SO" "$WORK/prebuilt/gsplat_cuda.so"; fi || exit 4
    cp -r "$("$PY" -c 'import gsplat, os; print(os.path.dirname(gsplat.__file__))')" "$WORK/overlay/gsplat" || exit 4
    cat > "$WORK/overlay/gsplat/csrc.py" <<'EOF'
"""Written by bench/gpu_run.sh: gsplat's CUDA extension from a prebuilt gsplat_cuda.so (OPENGAFF_GSPLAT_SO).
gsplat.cuda._backend imports this first and JIT-compiles only on ImportError."""
import importlib.util
import os
import sys

_path = os.environ.get("OPENGAFF_GSPLAT_SO", "")
try:
    _spec = importlib.util.spec_from_file_location("gsplat_cuda", _path)  # PyInit_gsplat_cuda
    _mod = importlib.util.module_from_spec(_spec)
    _spec.loader.exec_module(_mod)
except Exception as e:  # wrong torch/CUDA ABI, missing file: let gsplat build its own
    print(f"gpu_run: prebuilt {_path!r} did not load ({type(e).__name__}: {e}); gsplat JIT-compiles", file=sys.stderr)
    raise ImportError(str(e)) from None
sys.modules[__name__] = _mod
EOF
    export OPENGAFF_GSPLAT_SO="$WORK/prebuilt/gsplat_cuda.so" PYTHONPATH="$WORK/overlay:$PYTHONPATH"
  fi
  export TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-$("$PY" -c \
    "import torch; print('%d.%d' % torch.cuda.get_device_capability())")} MAX_JOBS=${MAX_JOBS:-$(nproc)}
  step gsplat "$PY" - <<'EOF'
import os, time, torch
t0 = time.time()
from gsplat.cuda._backend import _C
assert _C is not None, "gsplat's CUDA extension is unavailable (no nvcc?)"
src = getattr(_C, "__file__", "?")
print(f"gsplat extension {src} ready in {time.time() - t0:.1f} s "
      f"(TORCH_CUDA_ARCH_LIST={os.environ['TORCH_CUDA_ARCH_LIST']}, MAX_JOBS={os.environ['MAX_JOBS']})")
from gsplat import rasterization  # one tiny render: the kernels run on this card
n, d = 64, torch.device("cuda")
means = torch.randn(n, 3, device=d) * 0.3 + torch.tensor([0, 0, 3.0], device=d)
quats = torch.zeros(n, 4, device=d)
quats[:, 0] = 1
K = torch.tensor([[[64.0, 0, 32], [0, 64, 32], [0, 0, 1]]], device=d)
img, _, _ = rasterization(means, quats, torch.full((n, 3), 0.05, device=d), torch.full((n,), 0.8, device=d),
                          torch.rand(n, 3, device=d), torch.eye(4, device=d)[None], K, 64, 64)
assert torch.isfinite(img).all() and img.abs().sum() > 0
print("gsplat render ok")
EOF
  [[ $? -eq 0 ]] || { echo "gpu_run: gsplat is not usable; stopping"; printf '%s\n' "${SUMMARY[@]}"; exit 4; }
  LOADED=$("$PY" -c "from gsplat.cuda._backend import _C; print(_C.__file__)" 2>/dev/null)
  if [[ -n $GSPLAT_SO && $LOADED != "${OPENGAFF_GSPLAT_SO:-}" ]]; then  # it fell back: no more warnings per process
    echo "gpu_run: the prebuilt extension was not used; gsplat built its own"
    export PYTHONPATH=${PYTHONPATH#"$WORK/overlay:"}
  fi
  BUILT="$TORCH_EXTENSIONS_DIR/gsplat_cuda/gsplat_cuda.so"
  if [[ $LOADED == "$BUILT" && -f $BUILT ]]; then
    gzip -c "$BUILT" > "$OUT/gsplat_cuda.so.gz" && echo "kept $OUT/gsplat_cuda.so.gz for --gsplat-so"
  fi
elif [[ -n $SMOKE ]]; then
  echo "=== gsplat: no CUDA device, skipped (smoke run)"
else
  echo "gpu_run: no CUDA device here; use --smoke for a CPU dry run"; exit 4
fi

# ---- 3. GPU tests, 4. benchmarks
if wants tests; then
  PYTEST="'$PY' -m pytest -m gpu -q -p no:cacheprovider tests"
  step tests bash -c "set -o pipefail; $PYTEST 2>&1 | tee '$OUT/pytest_gpu.log'"
fi
for b in stage1 fused query preprocess e2e parity; do
  var="${b^^}_ARGS"  # e.g. E2E_ARGS="--stages '' " STAGE1_ARGS="--profile 10": extra arguments for one script
  eval "extra=(${!var:-})"
  if wants "$b"; then step "$b" "$PY" -m "bench.$b" --out "$OUT" $SMOKE "${extra[@]}"; fi
done

echo; echo "=== summary ($OUT)"; printf '%s\n' "${SUMMARY[@]}"
exit $FAILED
