"""Gauss-Newton normal equations of point-to-point and point-to-plane residuals, reduced in float64.

The residual of a pair is ``r = T·p − q``; the twist is ``(ρ translation, φ rotation)`` of a left perturbation
``T ← exp(ξ)·T``, so ``∂(T·p)/∂ξ = [I, −[T·p]×]``. A residual along a unit direction ``n`` has the row
``[nᵀ, (T·p × n)ᵀ]``: point-to-point uses ``n = e₀, e₁, e₂``, point-to-plane the target normal. Each pair is
weighted by Geman-McClure, ``w = κ² / (κ + e²)²`` with ``e²`` the squared residual (m²), so the kernel scale
``κ`` is a squared distance (m²): ``w = 1`` at ``e = 0`` and ``1/4`` at ``e² = κ`` (KISS-ICP's formula, whose
callers pass a length in metres as the number ``κ``).

A system kernel's thread starts from :func:`no_pairs`, accumulates its pairs in registers (:func:`add_pair`) and
adds them once into the device-memory :class:`NormalEquations` (:func:`flush`), which keeps the float64 atomics
few. On CUDA the threads add into one of ``R`` partial rows (thread ``t`` into row ``1 + t mod R``), so no more than
``threads / R`` atomics meet at one address, and :func:`fold_partials` adds the rows into row 0; on the CPU
(``R = 0``, one thread) the sum goes straight to row 0. (The partial sums are plain locals, not a struct: a struct
carried through a loop's branches costs the CPU ICP pass 30%.)
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

PLANE_EPS = wp.constant(wp.float64(1e-24))  # a squared normal length below this: point-to-point


@wp.struct
class NormalEquations:
    """The reduced system in device memory: ``JᵀWJ``, ``JᵀWr``, ``χ²`` and the pair count, row 0 the total and rows
    ``1 … R`` the partial sums a system launch adds into before :func:`fold_partials` (none on the CPU)."""

    H: wp.array(dtype=wp.spatial_matrixd)
    g: wp.array(dtype=wp.spatial_vectord)
    chi2: wp.array(dtype=wp.float64)
    pairs: wp.array(dtype=wp.int32)


@wp.func
def clear(system: NormalEquations, row: int):
    """Zero row ``row`` of ``system`` (row 0: the sums a system launch adds into)."""
    system.H[row] = wp.spatial_matrixd()
    system.g[row] = wp.spatial_vectord()
    system.chi2[row] = wp.float64(0.0)
    system.pairs[row] = 0


@wp.func
def geman_mcclure(e2: wp.float64, kernel: wp.float64) -> wp.float64:
    """The weight ``κ² / (κ + e²)²`` of a squared residual ``e2`` (m²) under the kernel scale ``κ`` (m²)."""
    return kernel * kernel / ((kernel + e2) * (kernel + e2))


@wp.func
def no_pairs():
    """The empty partial system ``(H, g, χ², pairs)`` a thread starts from."""
    return wp.spatial_matrixd(), wp.spatial_vectord(), wp.float64(0.0), int(0)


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
    """Add the pair ``(x = T·p, q)`` to ``(H, g, χ²)``: point-to-plane along ``n`` when ``n`` is non-zero, else
    point-to-point."""
    r = x - q
    n2 = wp.dot(n, n)
    one = wp.float64(1.0)
    zero = wp.float64(0.0)
    if n2 > PLANE_EPS:
        u = n / wp.sqrt(n2)
        res = wp.dot(u, r)
        e2 = res * res
        w = geman_mcclure(e2, kernel)
        H, g = add_row(H, g, x, u, res, w)
        return H, g, chi2 + w * e2
    e2 = wp.dot(r, r)
    w = geman_mcclure(e2, kernel)
    H, g = add_row(H, g, x, wp.vec3d(one, zero, zero), r[0], w)
    H, g = add_row(H, g, x, wp.vec3d(zero, one, zero), r[1], w)
    H, g = add_row(H, g, x, wp.vec3d(zero, zero, one), r[2], w)
    return H, g, chi2 + w * e2


@wp.func
def flush(H: wp.spatial_matrixd, g: wp.spatial_vectord, chi2: wp.float64, pairs: int, out: NormalEquations, t: int):
    """Add thread ``t``'s partial system into its row of the outputs (row 0 where there are no partial rows); a
    thread without pairs holds zeros and adds nothing (no atomics for idle threads)."""
    if pairs == 0:
        return
    partials = out.H.shape[0] - 1
    row = int(0)
    if partials > 0:
        row = 1 + t % partials
    wp.atomic_add(out.H, row, H)
    wp.atomic_add(out.g, row, g)
    wp.atomic_add(out.chi2, row, chi2)
    wp.atomic_add(out.pairs, row, pairs)


@wp.func
def block_sums(system: NormalEquations, first: int, lane: int):
    """The sums of ``system``'s rows ``first, first + 1, …`` over the block, every thread told, each row zeroed once
    read (thread ``lane`` reads rows ``first + lane, first + lane + block_dim, …``; tiles add the threads' shares):
    ``(H, g, χ², pairs)``. Every thread of the block must call it."""
    H, g, chi2, pairs = no_pairs()
    for r in range(first + lane, system.H.shape[0], wp.block_dim()):
        H += system.H[r]
        g += system.g[r]
        chi2 += system.chi2[r]
        pairs += system.pairs[r]
        clear(system, r)
    return (wp.tile_sum(wp.tile(H, preserve_type=True))[0], wp.tile_sum(wp.tile(g, preserve_type=True))[0],
            wp.tile_sum(wp.tile(chi2))[0], wp.tile_sum(wp.tile(pairs))[0])


@wp.kernel
def fold_partials(out: NormalEquations, rows_per_thread: int):
    """Thread ``k`` adds partial rows ``1 + k·rows_per_thread …`` into row 0 and zeroes them."""
    k = wp.tid()
    H, g, chi2, pairs = no_pairs()
    first = 1 + k * rows_per_thread
    for r in range(first, wp.min(first + rows_per_thread, out.H.shape[0])):
        H += out.H[r]
        g += out.g[r]
        chi2 += out.chi2[r]
        pairs += out.pairs[r]
        clear(out, r)
    wp.atomic_add(out.H, 0, H)
    wp.atomic_add(out.g, 0, g)
    wp.atomic_add(out.chi2, 0, chi2)
    wp.atomic_add(out.pairs, 0, pairs)
