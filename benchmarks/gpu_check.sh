#!/usr/bin/env bash
# GPU check for a session that is lent a CUDA machine (the `run` device tool; ~15 min of device time).
# Run from the repository root: `bash benchmarks/gpu_check.sh [tests|compare|paper|all]` (default all;
# one command may run at most 10 min, so the parts can be run one call each) — it installs polarface from this checkout,
# runs the tests marked `cuda` and the speed benchmarks on the GPU, and writes everything to $OUT
# (default ./gpu-check-out). The device machine has no network: it uses the Python (and CUDA torch)
# found there; missing pure-Python dependencies are reported in $OUT/env.txt.
set -uo pipefail
OUT="${OUT:-$PWD/gpu-check-out}"
mkdir -p "$OUT"
export OMP_WAIT_POLICY=PASSIVE PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
PY="${PYTHON:-python3}"
{
  date -u; nvidia-smi || true
  "$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available(), torch.version.cuda)"
  # install from the repo without touching the machine's torch (no network: --no-deps, no build isolation)
  "$PY" -m pip install --no-deps --no-build-isolation -e . 2>&1 | tail -2 || echo "pip install failed; using PYTHONPATH"
  for m in numpy scipy embreex OpenEXR cv2 PIL plyfile tqdm flip_evaluator numba pytest; do
    "$PY" -c "import $m" 2>/dev/null && echo "ok $m" || echo "MISSING $m"
  done
} > "$OUT/env.txt" 2>&1
cat "$OUT/env.txt"

STEP="${1:-all}"
if [[ $STEP == all || $STEP == tests ]]; then
# 1. the cuda tests (~1 min)
timeout 150 "$PY" -m pytest -q -m cuda tests/test_cuda.py -rs 2>&1 | tee "$OUT/pytest-cuda.txt"

fi
if [[ $STEP == all || $STEP == compare ]]; then
# 2. reference vs fast on the demo's capture and preset, on the GPU (the fast backend runs the
#    reference there: a CPU kernel), iteration rates + whole runs with quality
timeout 200 "$PY" -m benchmarks.speed --compare --synth tiny --preset smoke --device cuda --iterations 20 \
  --out "$OUT/compare" 2>&1 | tail -40 | tee "$OUT/compare.txt"
fi

# 3. the full-scale paper point: 4096² textures, 35 photos 3840x2160 + 210 video 1920x1080 a polarization;
#    a few iterations a level: time per iteration, CUDA peak memory, records per iteration; under
#    --memory-budget 6 GB (the target; MEMORY_BUDGET_MB to change it), the plan's memory levers set for it
if [[ $STEP == all || $STEP == paper ]]; then
timeout "${PAPER_TIMEOUT:-240}" "$PY" -m benchmarks.speed --paper-only --device cuda --iterations 5 --out "$OUT/speed" \
  --memory-budget "${MEMORY_BUDGET_MB:-6144}" \
  2>&1 | tail -60 | tee "$OUT/speed.txt"
fi
ls -la "$OUT" "$OUT"/* > "$OUT/listing.txt" 2>&1
