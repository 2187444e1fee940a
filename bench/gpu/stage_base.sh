#!/usr/bin/env bash
# Stage an earlier commit's package as the baseline that bench/gpu_run.sh profiles in the same GPU call:
#   bash bench/gpu/stage_base.sh COMMIT    -> .device/base_pkg.tar.gz (kdd_warp with its kernels inside, no
#                                             weights) and .device/base_cache.tar.xz (its sm_90 cubins)
set -euo pipefail
commit=$(git rev-parse --short "$1")
tmp=$(mktemp -d)
git archive "$commit" kdd_warp kernels | tar -x -C "$tmp"
mv "$tmp/kernels" "$tmp/kdd_warp/kernels"
echo "$commit" > "$tmp/kdd_warp/BASE_COMMIT"
tar -czf .device/base_pkg.tar.gz --exclude="*.pt" -C "$tmp" kdd_warp
(cd "$tmp" && PYTHONPATH="$tmp" python3 "$OLDPWD/bench/gpu/cache.py" build "$OLDPWD/.device/base_cache.tar.xz" | tail -1)
rm -rf "$tmp"
ls -la .device/base_pkg.tar.gz .device/base_cache.tar.xz
