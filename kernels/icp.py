"""ICP's system kernels: the normal equations of given pairs, and of nearest-neighbour pairs found in the same pass.

Rows, weights and the float64 reduction are :mod:`.normal_equations`'s; threads take strided subsets of the pairs
(``t, t + stride, …`` with ``stride`` the launch size) and add their sums once. The per-pair arrays are kernel
arguments of their own, not struct fields: Warp specialises the strides of contiguous top-level arrays only.
"""

import warp as wp

from .cellgrid import NearestCache, NearestIndex, nearest_cached
from .gauss_newton import GaussNewtonRun, running
from .normal_equations import NormalEquations, add_pair, flush, no_pairs

wp.set_module_options({"enable_backward": False})


@wp.func
def normal_of(normals: wp.array(dtype=wp.vec3d), has_normals: bool, j: int) -> wp.vec3d:
    """Normal ``j``, zero (point-to-point) when there are none."""
    if has_normals:
        return normals[j]
    return wp.vec3d()


@wp.kernel
def normal_equations(
    src: wp.array(dtype=wp.vec3d),
    tgt: wp.array(dtype=wp.vec3d),
    normals: wp.array(dtype=wp.vec3d),
    transform: wp.mat44d,
    kernel: wp.float64,
    stride: int,
    out: NormalEquations,
):
    """Pairs ``(src[i], tgt[i])`` with normals per pair (an empty array: all point-to-point), Geman-McClure scale
    ``kernel`` (m²)."""
    H, g, chi2, pairs = no_pairs()
    has_normals = normals.shape[0] > 0
    i = wp.tid()
    while i < src.shape[0]:
        x = wp.transform_point(transform, src[i])
        H, g, chi2 = add_pair(H, g, chi2, x, tgt[i], normal_of(normals, has_normals, i), kernel)
        pairs += 1
        i += stride
    flush(H, g, chi2, pairs, out, wp.tid())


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
