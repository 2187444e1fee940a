#!/usr/bin/env bash
# On the GPU machine, from the repo root (after ../shared/device/stage.sh here and carry [".device"]):
#   bash bench/gpu_run.sh [pytest args...]   the CUDA test subset and the GPU benchmark suite
#   GPU_TRAIN_MINUTES=8 bash bench/gpu_run.sh train
#                                            TCKDD training on CUDA (bench/train_tckdd.py), weights to $OUT
# Installs the CUDA-only Warp bundle and kdd_warp into /tmp/site; logs go to $OUT.
set -uo pipefail
bash .device/warp-1.19.0-sm90/install.sh >/dev/null || exit 1
export PYTHONPATH=/tmp/site:${PYTHONPATH:-} PYTHONUNBUFFERED=1 KDD_WARP_TEST_DEVICES=cuda NCCL_NVLS_ENABLE=0
python3 -m pip install -q --no-deps --no-build-isolation --target /tmp/site . || exit 1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
python3 -c "import warp, torch; print('warp', warp.__version__, 'torch', torch.__version__)" | tee -a "$OUT/gpu.txt"
if [ "${1:-}" = train ]; then
  name=tckdd_kitti_gpu.pt
  python3 bench/train_tckdd.py --out /tmp/run --width "${GPU_TRAIN_WIDTH:-0.39}" --scenes 24 --device cuda \
    --steps 100000 --min-distance 10 3 --max-tilt 8 --minutes "${GPU_TRAIN_MINUTES:-8}" --checkpoint-every 100 \
    --ship "$name" --rotations 8 --note "$(head -1 "$OUT/gpu.txt"), ${GPU_TRAIN_MINUTES:-8} min" 2>&1 | tr '\r' '\n' \
    | awk '!/^train:/ || NR % 500 == 1' | tee "$OUT/train.log"
  cp "kdd_warp/models/weights/$name" "kdd_warp/models/weights/${name%.pt}.json" /tmp/run/loss.png "$OUT/"
  exit
fi
cd /tmp && timeout ${TEST_TIMEOUT:-270} python3 -m pytest "$OLDPWD/tests" -q -p no:cacheprovider --timeout=200 -n ${TEST_WORKERS:-8} -m "kernel and not slow" "$@" 2>&1 | tee "$OUT/tests.log" | tail -30
cd "$OLDPWD" && timeout ${SUITE_TIMEOUT:-240} python3 bench/gpu_suite.py --json "$OUT/gpu_suite.json" ${SUITE_ARGS:-} 2>&1 | tee "$OUT/gpu_suite.log"
