#!/usr/bin/env bash
# The one command of a GPU call, from the repo root there. Here first (docs/gpu.md):
#   bash ../shared/device/stage.sh                          # Warp bundle, test-plugin wheels, on-gpu.sh -> .device/
#   python bench/gpu/cache.py build .device/kernel_cache.tar.xz   # sm_90 cubins of exactly this tree
#   python tests/real_pairs.py pack                         # the real pairs the register tests need (< 1 MB)
# optionally `bash bench/gpu/stage_base.sh COMMIT` (a baseline profiled in the same call) and the KeOps wheels in
# .device/keops; then `run` with carry [".device"] and:
#   bash bench/gpu_run.sh [pytest args...]   the sweep profiles (baseline first), the GPU benchmark suite, then every
#                                            test taking the `device` fixture (slow ones too) on CUDA, each under a
#                                            timeout that survives a hang
#   GPU_TRAIN_MINUTES=8 bash bench/gpu_run.sh train         TCKDD training on CUDA, weights to $OUT
# Switches: STEPS (which steps, in which order: see below; `heaps` runs bench/gpu/neighbor_heaps.py, `blocks` the
# sweep per BLOCK_DIMS="64 32" threads a system block, `ab` / `front_ab` / `register_ab` the staged baseline and the
# tree alternately AB_ROUNDS times (the ICP-mode sweep / the TCKDD front-end / register()), `icp`
# bench/gpu/profile_icp.py (`icp_ab` alternately), `ops` bench/gpu/profile_ops.py, `suite_ab` the
# suite's ops alternately), PROFILE_RUNS=
# "icp:doubt tckdd:always" (mode:schedule), PROFILE_FRAMES, BATCH_MODES=icp,auto (the BatchOdometry benchmark,
# K = 1…16; BATCH_ARGS, BATCH_ROWS), FRONT_END=1 (the TCKDD front-end piece by piece; FRONT_END_ARGS="--top 16"),
# REGISTER=1 (register() per pair; REGISTER_ARGS="--profile"), SKIP_BASE=1, SKIP_SUITE=1, the TEST_/SUITE_/PROFILE_/
# BATCH_ TIMEOUTs.
# Everything is written to $OUT as it goes (at most 8 files come back): install.txt (card and versions last),
# failures.txt (each failing test and its first error line, as it fails; counts last), tests.log, cache.txt,
# gpu_suite.json, gpu_suite.log, profile.txt (bench/gpu/profile_sweep.py, bench/sweep_syncs.py and the batch
# benchmark's log) and batch.json.
set -uo pipefail
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
CACHE=.device/kernel_cache.tar.xz
[ -f "$CACHE" ] || { echo "no $CACHE: every module compiles here" | tee "$OUT/cache.txt"; CACHE=; }
bash .device/on-gpu.sh $CACHE 2>&1 | tee "$OUT/install.txt" | tail -3
[ "${PIPESTATUS[0]}" = 0 ] || exit 1
# KeOps, the kNN anchor of bench/gpu_suite.py, when staged: pure-Python wheels in .device/keops (pykeops, keopscore,
# pybind11: `pip download` + `pip wheel` here); it compiles its kernels there with the image's CUDA
[ -d .device/keops ] && python3 -m pip install -q --no-index --no-deps --target /tmp/site .device/keops/*.whl \
  2>&1 | tail -2 | tee -a "$OUT/install.txt"
# KISS-ICP, the odometry anchor, when staged: its cp312 wheel and pydantic's in .device/kiss (`pip download --no-deps
# --only-binary=:all: --python-version 3.12 kiss-icp==1.3.0 pydantic pydantic-core pydantic-settings …`); the first
# profile then runs it over the same sweeps (profile_sweep.py --kiss)
KISS=
[ -d .device/kiss ] && python3 -m pip install -q --no-index --no-deps --target /tmp/site .device/kiss/*.whl \
  2>&1 | tail -2 | tee -a "$OUT/install.txt" && KISS=--kiss
export PYTHONPATH=/tmp/site:$PWD/bench/gpu:${PYTHONPATH:-} PYTHONUNBUFFERED=1 KDD_WARP_TEST_DEVICES=cuda
export WARP_CACHE_PATH=/tmp/warp-cache NCCL_NVLS_ENABLE=0 FAILURE_LOG="$OUT/failures.txt"
compiled() {  # which modules Warp had to build on this machine (none, when the archive matches the tree)
  local base=(); [ -f .device/base_cache.tar.xz ] && base=(--also .device/base_cache.tar.xz)
  [ -n "$CACHE" ] && python3 bench/gpu/cache.py compiled "$CACHE" "$WARP_CACHE_PATH" "${base[@]}" \
    | tee -a "$OUT/cache.txt"
}
if [ "${1:-}" = train ]; then
  name=tckdd_kitti_gpu.pt
  (cd /tmp && python3 -m kdd_warp.cli train --source recipe --out /tmp/run --width "${GPU_TRAIN_WIDTH:-0.39}" \
    --scenes 24 --device cuda --steps 100000 --min-distance 10 3 --max-tilt 8 --minutes "${GPU_TRAIN_MINUTES:-8}" \
    --checkpoint-every 100 --threads 1 --ship "$name" --rotations 8 \
    --note "$(tail -2 "$OUT/install.txt" | head -1), ${GPU_TRAIN_MINUTES:-8} min") 2>&1 | tr '\r' '\n' \
    | awk '!/^train:/ || NR % 500 == 1' | tee "$OUT/train.log"
  w=/tmp/site/kdd_warp/models/weights  # --ship writes beside the installed package
  cp "$w/$name" "$w/${name%.pt}.json" /tmp/run/loss.png "$OUT/"
  exit
fi
# Steps, in the order STEPS names them (default: base profiles front_end register syncs batch suite tests: the
# figures first, so a call cut short keeps them; a step whose switch is unset does nothing).
# base: the baseline in the same call, when staged: .device/base_pkg.tar.gz (the package of an earlier commit,
# kernels inside) and .device/base_cache.tar.xz (its cubins), made by `bash bench/gpu/stage_base.sh COMMIT`; with
# BATCH_MODES set, its ICP-mode batch benchmark (K = 1, 4, 16) too
base() {
  [ -f .device/base_pkg.tar.gz ] && [ -z "${SKIP_BASE:-}" ] || return 0
  mkdir -p /tmp/base && tar -xzf .device/base_pkg.tar.gz -C /tmp/base
  [ -f .device/base_cache.tar.xz ] && python3 bench/gpu/cache.py unpack .device/base_cache.tar.xz "$WARP_CACHE_PATH"
  echo "== baseline: $(cat /tmp/base/kdd_warp/BASE_COMMIT 2>/dev/null)" | tee -a "$OUT/profile.txt"
  (cd /tmp && PYTHONPATH=/tmp/base:$PYTHONPATH timeout "${PROFILE_TIMEOUT:-90}" python3 "$OLDPWD/bench/gpu/profile_sweep.py" \
    --mode icp --frames "${PROFILE_FRAMES:-60}" 2>&1 | tee -a "$OUT/profile.txt"
   PYTHONPATH=/tmp/base:$PYTHONPATH timeout 60 python3 "$OLDPWD/bench/sweep_syncs.py" --device cuda --azimuth 2000 \
    --frames 14 2>&1 | grep "per sweep" | tee -a "$OUT/profile.txt"
   [ -z "${BATCH_MODES:-}" ] || PYTHONPATH=/tmp/base:$PYTHONPATH timeout "${BATCH_TIMEOUT:-150}" python3 \
    "$OLDPWD/bench/bench_batch_odometry.py" --device cuda --modes icp --drives 1,4,16 --rounds 1 2>&1 \
    | grep -v KITTI | tee -a "$OUT/profile.txt")
  echo "== this tree" | tee -a "$OUT/profile.txt"
}
profiles() {
  for run in ${PROFILE_RUNS:-icp:doubt}; do  # mode:schedule
    timeout "${PROFILE_TIMEOUT:-90}" python3 bench/gpu/profile_sweep.py --mode "${run%%:*}" --schedule "${run#*:}" \
      --frames "${PROFILE_FRAMES:-60}" $KISS 2>&1 | tee -a "$OUT/profile.txt"
    KISS=
  done
}
front_end() {  # FRONT_END=1: the TCKDD front-end piece by piece (rotations 1 graphed and eager, 8 as register())
  [ -n "${FRONT_END:-}" ] || return 0
  for run in "1" "1 --eager" "8"; do timeout 60 python3 bench/gpu/profile_front_end.py --rotations $run \
    ${FRONT_END_ARGS:-} 2>&1 | tee -a "$OUT/profile.txt"; done
}
register() {  # REGISTER=1: register() per pair and stage, TCKDD and FPFH, on the packed real pairs and generated ones
  [ -n "${REGISTER:-}" ] || return 0
  timeout 90 python3 bench/gpu/profile_register.py ${REGISTER_ARGS:-} 2>&1 | tee -a "$OUT/profile.txt"
}
syncs() {
  (cd /tmp && timeout 60 python3 "$OLDPWD/bench/sweep_syncs.py" --device cuda --azimuth 2000 --frames 14 2>&1 \
    | tee -a "$OUT/profile.txt")
}
batch() {  # BATCH_MODES=icp,auto: bench/bench_batch_odometry.py for K = 1…16 drives (log appended to profile.txt);
  # BATCH_ARGS: more of its arguments; BATCH_ROWS="1 4": once per --rows-per-thread (batch_R.json each)
  [ -n "${BATCH_MODES:-}" ] || return 0
  for rows in ${BATCH_ROWS:-default}; do
    local extra="" name=batch
    [ "$rows" = default ] || { extra="--rows-per-thread $rows"; name=batch_$rows; }
    echo "== batch benchmark ${extra:-(default rows per thread)}" | tee -a "$OUT/profile.txt"
    timeout "${BATCH_TIMEOUT:-150}" python3 bench/bench_batch_odometry.py --device cuda --modes "$BATCH_MODES" \
      --json "$OUT/$name.json" ${BATCH_ARGS:-} $extra 2>&1 | tee -a "$OUT/profile.txt" | tail -30
  done
}
blocks() {  # BLOCK_DIMS="64 32": the ICP-mode sweep with its system launches in blocks of that many threads
  for b in ${BLOCK_DIMS:-}; do
    timeout 60 python3 bench/gpu/profile_sweep.py --block-dim "$b" --profiled 10 2>&1 \
      | grep -E "^mode|GPU busy|icp_system|gauss_newton_step|fold_partials" | tee -a "$OUT/profile.txt"
  done
}
alternate() {  # $1: the lines to keep (grep -E); the rest: a bench script and its arguments, run by the staged
  # baseline and this tree alternately, AB_ROUNDS times (hosts differ 2x between calls: compare within one)
  [ -f .device/base_pkg.tar.gz ] || { echo "ab: no staged baseline" | tee -a "$OUT/profile.txt"; return 0; }
  mkdir -p /tmp/base && tar -xzf .device/base_pkg.tar.gz -C /tmp/base
  cp -n kdd_warp/models/weights/*.pt /tmp/base/kdd_warp/models/weights/  # the package is staged without them
  [ -f .device/base_cache.tar.xz ] && python3 bench/gpu/cache.py unpack .device/base_cache.tar.xz "$WARP_CACHE_PATH"
  local keep=$1 script=$2; shift 2
  for _ in $(seq "${AB_ROUNDS:-2}"); do
    (cd /tmp && PYTHONPATH=/tmp/base:$PYTHONPATH timeout 60 python3 "$OLDPWD/$script" "$@" 2>&1 | grep -E "$keep" \
      | sed "s/^/base $(cat /tmp/base/kdd_warp/BASE_COMMIT) /" | tee -a "$OUT/profile.txt")
    timeout 60 python3 "$script" "$@" 2>&1 | grep -E "$keep" | sed 's/^/tree /' | tee -a "$OUT/profile.txt"
  done
}
ab() {  # the ICP-mode sweep (profile_sweep.py), the baseline and this tree alternately
  alternate "^mode|GPU busy|Synchronize|GraphLaunch|MemcpyAsync|cudaLaunchKernel|cuLaunchKernel" \
    bench/gpu/profile_sweep.py --profiled 5
}
register_ab() {  # register() per pair (profile_register.py, FPFH then TCKDD), the baseline and this tree alternately
  alternate "^cuda register" bench/gpu/profile_register.py
}
suite_ab() {  # bench/gpu_suite.py's op cases (SUITE_AB_ONLY names them), the baseline and this tree alternately
  alternate "^(radius|knn|grid|kpconv|estimate|fpfh|match|ransac|icp)" bench/gpu_suite.py --no-odometry \
    --only ${SUITE_AB_ONLY:-kpconv knn estimate_normals fpfh match}
}
icp_ab() {  # the Gauss-Newton run's GPU time (profile_icp.py, events), the baseline and this tree alternately
  alternate "Gauss-Newton|us  start" bench/gpu/profile_icp.py
}
front_ab() {  # the TCKDD front-end (profile_front_end.py, rotations 1), the baseline and this tree alternately
  alternate "front-end|^  [a-z]" bench/gpu/profile_front_end.py --rotations 1
}
icp() {  # bench/gpu/profile_icp.py: the Gauss-Newton run's GPU time by events, its launches in graphs
  timeout 90 python3 bench/gpu/profile_icp.py 2>&1 | tee -a "$OUT/profile.txt"
}
ops() {  # bench/gpu/profile_ops.py: each suite op's kernels, syncs and launches per call (OPS="knn fpfh": some)
  timeout 150 python3 bench/gpu/profile_ops.py ${OPS:+--only $OPS} 2>&1 | tee -a "$OUT/ops.txt"
}
heaps() {  # the neighbour searches with their heaps in the thread against in the output rows
  timeout 120 python3 bench/gpu/neighbor_heaps.py 2>&1 | tee -a "$OUT/profile.txt"
}
suite() {
  [ -z "${SKIP_SUITE:-}" ] || return 0
  timeout "${SUITE_TIMEOUT:-180}" python3 bench/gpu_suite.py --json "$OUT/gpu_suite.json" ${SUITE_ARGS:-} 2>&1 \
    | tee "$OUT/gpu_suite.log" | tail -40
}
# tests: -m "kernel or cuda", the tests that take the device fixture or need CUDA (the script's arguments added). A
# test past its timeout ends its xdist worker (thread method: a hung kernel cannot be interrupted, only its process
# ended); xdist reports the test failed, starts another worker and goes on.
tests() {
  (cd /tmp && timeout "${TEST_TIMEOUT:-330}" python3 -m pytest "$OLDPWD/tests" -q -p no:cacheprovider -p failure_log \
    -n "${TEST_WORKERS:-8}" --timeout="${PER_TEST_TIMEOUT:-180}" --timeout-method=thread -m "kernel or cuda" \
    "$@" 2>&1 | tee "$OUT/tests.log" | tail -25)
}
for step in ${STEPS:-base profiles front_end register syncs batch suite tests}; do
  "$step" "$@"
done
compiled
