#!/usr/bin/env bash
# On the GPU machine, from the repo root. Here first: `bash ../shared/device/stage.sh` (the CUDA-only Warp bundle;
# where it has none, `python bench/gpu/bundle.py` packs this machine's Warp in two parts, see docs/gpu.md) and
# `python bench/gpu/cache.py build .device/kernel_cache.tar.xz` (sm_90 cubins of this tree); then `run` with
# carry [".device/warp-1.20.1-sm90", ".device/kernel_cache.tar.xz"]:
#   bash bench/gpu_run.sh [pytest args...]   the CUDA test subset, then the GPU benchmark suite
#   GPU_TRAIN_MINUTES=8 bash bench/gpu_run.sh train
#                                            TCKDD training on CUDA (bench/train_tckdd.py), weights to $OUT
# Every log and result file is written to $OUT as it goes, so a run cut short keeps what it did.
set -uo pipefail
WARP_VERSION=1.20.1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
bash ".device/warp-$WARP_VERSION-sm90/install.sh" | tee "$OUT/install.txt" || exit 1
export PYTHONPATH=/tmp/site:${PYTHONPATH:-} PYTHONUNBUFFERED=1 KDD_WARP_TEST_DEVICES=cuda NCCL_NVLS_ENABLE=0
export WARP_CACHE_PATH=/tmp/warp-cache
python3 -m pip install -q --upgrade --no-deps --no-build-isolation --target /tmp/site . || exit 1
if [ -f .device/kernel_cache.tar.xz ]; then
  python3 bench/gpu/cache.py unpack .device/kernel_cache.tar.xz "$WARP_CACHE_PATH" | tee "$OUT/cache.txt"
else
  echo "no .device/kernel_cache.tar.xz: every module compiles here" | tee "$OUT/cache.txt"
fi
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
python3 -c "import warp, torch; print('warp', warp.__version__, 'torch', torch.__version__, 'cuda', torch.version.cuda)" \
  | tee -a "$OUT/gpu.txt"
compiled() {  # which modules Warp had to build on this machine (none, when the archive matches the tree)
  [ -f .device/kernel_cache.tar.xz ] && python3 bench/gpu/cache.py compiled .device/kernel_cache.tar.xz \
    "$WARP_CACHE_PATH" | tee -a "$OUT/cache.txt"
}
if [ "${1:-}" = train ]; then
  name=tckdd_kitti_gpu.pt
  python3 bench/train_tckdd.py --out /tmp/run --width "${GPU_TRAIN_WIDTH:-0.39}" --scenes 24 --device cuda \
    --steps 100000 --min-distance 10 3 --max-tilt 8 --minutes "${GPU_TRAIN_MINUTES:-8}" --checkpoint-every 100 \
    --ship "$name" --rotations 8 --note "$(head -1 "$OUT/gpu.txt"), ${GPU_TRAIN_MINUTES:-8} min" 2>&1 | tr '\r' '\n' \
    | awk '!/^train:/ || NR % 500 == 1' | tee "$OUT/train.log"
  cp "kdd_warp/models/weights/$name" "kdd_warp/models/weights/${name%.pt}.json" /tmp/run/loss.png "$OUT/"
  exit
fi
(cd /tmp && timeout "${TEST_TIMEOUT:-240}" python3 -m pytest "$OLDPWD/tests" -q -p no:cacheprovider --timeout=200 \
  -n "${TEST_WORKERS:-8}" -m "kernel and not slow" "$@" 2>&1 | tee "$OUT/tests.log" | tail -40)
compiled
timeout "${SUITE_TIMEOUT:-240}" python3 bench/gpu_suite.py --json "$OUT/gpu_suite.json" ${SUITE_ARGS:-} 2>&1 \
  | tee "$OUT/gpu_suite.log"
compiled
