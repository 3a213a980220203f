#!/usr/bin/env bash
# Issue 30's GPU checks, run on the device machine in one call (how to stage what it carries and
# how to call it: bench/bench_device.py's docstring). The image has torch, numpy, scipy, OpenCV,
# tqdm and matplotlib; trimesh comes as the staged wheel; open3d and viser are not needed.
# What comes back under $OUT (8 files at most): bench_device.jsonl (one JSON line per figure),
# the two training logs and the CPU report of the checkpoint trained on the GPU.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .device/whl/*.whl
export PYTHONPATH="/tmp/site:$PWD" PYTHONUNBUFFERED=1
OUT="${OUT:-/tmp/pvra-device-out}"
WORK=/tmp/pvra-bench-device  # runs and caches: thousands of files, kept off $OUT
mkdir -p "$OUT" "$WORK"
nvidia-smi -L || true
status=0
python3 bench/bench_device.py --data .device/views --out "$WORK" "$@" 2>&1 | tee "$OUT/bench_device.jsonl" || status=$?
for f in run_cuda/log.jsonl run_cpu/log.jsonl eval_cuda_checkpoint_on_cpu/report.md; do  # what there is, failed or not
    if [ -f "$WORK/$f" ]; then cp "$WORK/$f" "$OUT/${f//\//_}"; fi
done
exit "$status"
