#!/usr/bin/env bash
# On the GPU machine, from the repo root (after ../shared/device/stage.sh here and carry [".device"]):
#   bash bench/gpu_run.sh [pytest args...]
# Installs the CUDA-only Warp bundle and kdd_warp into /tmp/site, runs the CUDA test subset and the
# GPU benchmark suite; logs go to $OUT.
set -uo pipefail
bash .device/warp-1.19.0-sm90/install.sh >/dev/null || exit 1
export PYTHONPATH=/tmp/site:${PYTHONPATH:-} PYTHONUNBUFFERED=1 KDD_WARP_TEST_DEVICES=cuda NCCL_NVLS_ENABLE=0
python3 -m pip install -q --no-deps --no-build-isolation --target /tmp/site . || exit 1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
python3 -c "import warp, torch; print('warp', warp.__version__, 'torch', torch.__version__)" | tee -a "$OUT/gpu.txt"
cd /tmp && timeout ${TEST_TIMEOUT:-270} python3 -m pytest "$OLDPWD/tests" -q -p no:cacheprovider --timeout=200 -n ${TEST_WORKERS:-8} -m "kernel and not slow" "$@" 2>&1 | tee "$OUT/tests.log" | tail -30
cd "$OLDPWD" && timeout ${SUITE_TIMEOUT:-240} python3 bench/gpu_suite.py --json "$OUT/gpu_suite.json" ${SUITE_ARGS:-} 2>&1 | tee "$OUT/gpu_suite.log"
