"""ICP's system kernels: the normal equations of given pairs, and of nearest-neighbour pairs found in the same pass.

Rows, weights and the float64 reduction are :mod:`.normal_equations`'s; threads take strided subsets of the pairs
(``t, t + stride, …`` with ``stride`` the launch size) and add their sums once. The per-pair arrays are kernel
arguments of their own, not struct fields: Warp specialises the strides of contiguous top-level arrays only.
"""

from typing import Any

import warp as wp

from .cellgrid import NearestCache, NearestIndex, nearest_cached
from .gauss_newton import GaussNewtonRun, running
from .normal_equations import NormalEquations, add_pair, block_sums, flush, no_pairs

wp.set_module_options({"enable_backward": False})

FOLD_BLOCK_DIM = 256  # take_sums' block: the module's (a launch in another block size compiles the module again)


@wp.func
def normal_of(normals: wp.array(dtype=wp.vec3d), has_normals: bool, j: int) -> wp.vec3d:
    """Normal ``j``, zero (point-to-point) when there are none."""
    if has_normals:
        return normals[j]
    return wp.vec3d()


@wp.kernel
def normal_equations(
    src: wp.array(dtype=Any),
    tgt: wp.array(dtype=Any),
    normals: wp.array(dtype=Any),
    transform: wp.mat44d,
    kernel: wp.float64,
    stride: int,
    out: NormalEquations,
    bad: wp.array(dtype=wp.int32),
):
    """Pairs ``(src[i], tgt[i])`` (float32 or float64, taken to float64) with normals per pair (an empty array: all
    point-to-point), Geman-McClure scale ``kernel`` (m²); ``bad[0]``, ``bad[1]``, ``bad[2]`` set where a source,
    target or normal row holds NaN or inf (the op raises then, its sums unused)."""
    H, g, chi2, pairs = no_pairs()
    has_normals = normals.shape[0] > 0
    i = wp.tid()
    while i < src.shape[0]:
        p = wp.vec3d(src[i])
        q = wp.vec3d(tgt[i])
        n = wp.vec3d()
        if has_normals:
            n = wp.vec3d(normals[i])
        if not wp.isfinite(p):
            bad[0] = 1
        if not wp.isfinite(q):
            bad[1] = 1
        if not wp.isfinite(n):
            bad[2] = 1
        H, g, chi2 = add_pair(H, g, chi2, wp.transform_point(transform, p), q, n, kernel)
        pairs += 1
        i += stride
    flush(H, g, chi2, pairs, out, wp.tid())


OVERLOADS = {vec: wp.overload(normal_equations, {
    "src": wp.array(dtype=vec), "tgt": wp.array(dtype=vec), "normals": wp.array(dtype=vec), "transform": wp.mat44d,
    "kernel": wp.float64, "stride": int, "out": NormalEquations, "bad": wp.array(dtype=wp.int32)})
    for vec in (wp.vec3f, wp.vec3d)}  # by the pairs' type


@wp.kernel
def take_sums(system: NormalEquations, bad: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.float64)):
    """One block (a tiled launch): every row of ``system`` folded into ``out = [JᵀWJ (36, row major), JᵀWr (6), χ²,
    bad (3)]``, then the rows and ``bad`` zeroed for the next system."""
    _, lane = wp.tid()
    H_sum, g_sum, chi2_sum, _ = block_sums(system, 0, lane)
    if lane == 0:
        for j in range(6):
            for k in range(6):
                out[6 * j + k] = H_sum[j, k]
            out[36 + j] = g_sum[j]
        out[42] = chi2_sum
        for j in range(3):
            out[43 + j] = wp.float64(bad[j])
            bad[j] = 0


@wp.kernel
def nearest_normal_equations(
    index: NearestIndex,
    cache: NearestCache,
    src: wp.array(dtype=wp.vec3d),
    tgt: wp.array(dtype=wp.vec3d),
    normals: wp.array(dtype=wp.vec3d),
    kernel: wp.float64,
    stride: int,
    run: GaussNewtonRun,
):
    """ICP's correspondences and normal equations in one pass: each ``x = T·src[i]`` pairs with its nearest target
    within ``index.radius`` (``cellgrid.nearest_cached`` over the index's float32 targets, with the previous passes'
    answers in ``cache``) and adds that pair (point-to-plane where ``normals`` is non-empty and the normal
    non-zero) into ``run.system``. ``T = run.transform[0]``; nothing is done once the run has stopped
    (``kernels.gauss_newton``)."""
    if not running(run):
        return
    T = run.transform[0]
    H, g, chi2, pairs = no_pairs()
    has_normals = normals.shape[0] > 0
    i = wp.tid()
    while i < src.shape[0]:
        x = wp.transform_point(T, src[i])
        j, d2 = nearest_cached(index, cache, wp.vec3(x), i)
        if j >= 0:
            H, g, chi2 = add_pair(H, g, chi2, x, tgt[j], normal_of(normals, has_normals, j), kernel)
            pairs += 1
        i += stride
    flush(H, g, chi2, pairs, run.system, wp.tid())
