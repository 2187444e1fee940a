"""ICP normal equations: Gauss-Newton rows of point-to-point and point-to-plane residuals, reduced in float64.

The residual of a pair is ``r = T·p − q``; the twist is ``(ρ translation, φ rotation)`` of a left perturbation
``T ← exp(ξ)·T``, so ``∂(T·p)/∂ξ = [I, −[T·p]×]``. A residual along a unit direction ``n`` has the row
``[nᵀ, (T·p × n)ᵀ]``: point-to-point uses ``n = e₀, e₁, e₂``, point-to-plane the target normal. Each pair is
weighted by Geman-McClure, ``w = κ² / (κ + e²)²`` with ``e²`` the squared residual (KISS-ICP's convention).

Threads accumulate strided subsets of the pairs in registers and add them once into the outputs, which keeps
the float64 atomics few.
"""

import warp as wp

from .cellgrid import CellGrid, NearestCache, nearest_cached
from .gauss_newton import RUNNING

wp.set_module_options({"enable_backward": False})

PLANE_EPS = wp.constant(wp.float64(1e-24))


@wp.func
def add_row(
    H: wp.spatial_matrixd, g: wp.spatial_vectord, x: wp.vec3d, n: wp.vec3d, res: wp.float64, w: wp.float64
):
    """``H += w·JᵀJ``, ``g += w·Jᵀ·res`` for the row ``J = [nᵀ, (x × n)ᵀ]``."""
    c = wp.cross(x, n)
    J = wp.spatial_vectord(n[0], n[1], n[2], c[0], c[1], c[2])
    return H + w * wp.outer(J, J), g + (w * res) * J


@wp.func
def add_pair(
    H: wp.spatial_matrixd,
    g: wp.spatial_vectord,
    chi2: wp.float64,
    x: wp.vec3d,
    q: wp.vec3d,
    n: wp.vec3d,
    kernel: wp.float64,
):
    """Add the pair ``(x = T·p, q)``: point-to-plane along ``n`` when ``n`` is non-zero, else point-to-point."""
    r = x - q
    n2 = wp.dot(n, n)
    one = wp.float64(1.0)
    zero = wp.float64(0.0)
    if n2 > PLANE_EPS:
        u = n / wp.sqrt(n2)
        res = wp.dot(u, r)
        e2 = res * res
        w = kernel * kernel / ((kernel + e2) * (kernel + e2))
        H, g = add_row(H, g, x, u, res, w)
        return H, g, chi2 + w * e2
    e2 = wp.dot(r, r)
    w = kernel * kernel / ((kernel + e2) * (kernel + e2))
    H, g = add_row(H, g, x, wp.vec3d(one, zero, zero), r[0], w)
    H, g = add_row(H, g, x, wp.vec3d(zero, one, zero), r[1], w)
    H, g = add_row(H, g, x, wp.vec3d(zero, zero, one), r[2], w)
    return H, g, chi2 + w * e2


@wp.func
def flush(
    H: wp.spatial_matrixd,
    g: wp.spatial_vectord,
    chi2: wp.float64,
    out_H: wp.array(dtype=wp.spatial_matrixd),
    out_g: wp.array(dtype=wp.spatial_vectord),
    out_chi2: wp.array(dtype=wp.float64),
):
    """Add one thread's partial sums into the single-row outputs."""
    wp.atomic_add(out_H, 0, H)
    wp.atomic_add(out_g, 0, g)
    wp.atomic_add(out_chi2, 0, chi2)


@wp.kernel
def normal_equations(
    src: wp.array(dtype=wp.vec3d),
    tgt: wp.array(dtype=wp.vec3d),
    normals: wp.array(dtype=wp.vec3d),
    transform: wp.mat44d,
    kernel: wp.float64,
    stride: int,
    out_H: wp.array(dtype=wp.spatial_matrixd),
    out_g: wp.array(dtype=wp.spatial_vectord),
    out_chi2: wp.array(dtype=wp.float64),
):
    """Pairs ``(src[i], tgt[i])``, normals per pair (an empty array: all point-to-point); thread ``t`` takes
    pairs ``t, t + stride, …`` with ``stride`` the launch size."""
    H = wp.spatial_matrixd()
    g = wp.spatial_vectord()
    chi2 = wp.float64(0.0)
    zero = wp.vec3d()
    has_normals = normals.shape[0] > 0
    i = wp.tid()
    while i < src.shape[0]:
        n = zero
        if has_normals:
            n = normals[i]
        H, g, chi2 = add_pair(H, g, chi2, wp.transform_point(transform, src[i]), tgt[i], n, kernel)
        i += stride
    flush(H, g, chi2, out_H, out_g, out_chi2)


@wp.kernel
def nearest_normal_equations(
    coarse: CellGrid,
    fine: CellGrid,
    src: wp.array(dtype=wp.vec3d),
    tgt_search: wp.array(dtype=wp.vec3),
    tgt: wp.array(dtype=wp.vec3d),
    normals: wp.array(dtype=wp.vec3d),
    transform: wp.array(dtype=wp.mat44d),
    state: wp.array(dtype=wp.int32),
    radius: float,
    kernel: wp.float64,
    stride: int,
    margin: float,
    cache: NearestCache,
    out_H: wp.array(dtype=wp.spatial_matrixd),
    out_g: wp.array(dtype=wp.spatial_vectord),
    out_chi2: wp.array(dtype=wp.float64),
    out_pairs: wp.array(dtype=wp.int32),
):
    """ICP's correspondences and normal equations in one pass: each ``x = T·src[i]`` pairs with its nearest target
    within ``radius`` (``cellgrid.nearest_cached`` on grids ``coarse``, of cell ``radius``, and ``fine`` over
    ``tgt_search``, the float32 targets, with the previous passes' answers in ``cache``) and adds
    that pair (point-to-plane where ``normals`` is non-empty and the normal non-zero); thread ``t`` takes points
    ``t, t + stride, …``. ``T = transform[0]``; nothing is done once ``state`` says the Gauss-Newton run has
    stopped (``kernels.gauss_newton``)."""
    if state[1] != RUNNING:
        return
    T = transform[0]
    H = wp.spatial_matrixd()
    g = wp.spatial_vectord()
    chi2 = wp.float64(0.0)
    pairs = int(0)
    zero = wp.vec3d()
    has_normals = normals.shape[0] > 0
    i = wp.tid()
    while i < src.shape[0]:
        x = wp.transform_point(T, src[i])
        j, d2 = nearest_cached(coarse, fine, tgt_search, wp.vec3(x), radius, margin, cache, i)
        if j >= 0:
            n = zero
            if has_normals:
                n = normals[j]
            H, g, chi2 = add_pair(H, g, chi2, x, tgt[j], n, kernel)
            pairs += 1
        i += stride
    flush(H, g, chi2, out_H, out_g, out_chi2)
    wp.atomic_add(out_pairs, 0, pairs)
