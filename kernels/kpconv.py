"""Rigid kernel point convolution (KPConv) with linear influence, in float32 and float64.

The influence of support ``j`` on kernel point ``m`` of query ``i`` is
``h = max(0, 1 - |(s_j - q_i) - k_m| / sigma)``. Per chunk of query rows, :func:`influence` tabulates it as
``[rows, H, K]``; :func:`aggregate` forms the kernel-point aggregates ``A[i, m, c] = sum_j h_ijm f[j, c]``
(the matmul with the weights happens in torch) and :func:`scatter_features` its adjoint, straight from the
neighbour rows and features: no ``[M, H, K, 3]`` or ``[M, H, C]`` intermediates.

Launch dims of the channel kernels are ``(rows, channel_blocks)``: a thread handles one query row of a
chunk and ``c_block`` consecutive channels. On CUDA ``c_block = 1`` (coalesced channel reads, the
influence row shared by the warp); on the CPU back-end, which runs one thread at a time, ``c_block = C``.
:func:`influence` is blocked the same way over kernel points: a thread per entry on CUDA (coalesced stores), a
thread per neighbour slot on the CPU.
With one channel a thread and at most ``POINT_CAPACITY`` kernel points, :func:`channel_kernels` keep a row's
``K`` sums in registers: a neighbour's feature is read once, not once per kernel point (the same sums in the same
order). Neighbour entries ``>= N`` are padding: zero influence, skipped.
"""

from typing import Any, NamedTuple

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func
def channel_block(b: int, c_block: int, channels: int):
    """The channels ``[c0, c1)`` of channel block ``b``."""
    c0 = b * c_block
    return c0, wp.min(channels, c0 + c_block)


@wp.kernel
def influence(
    queries: wp.array(dtype=Any),
    supports: wp.array(dtype=Any),
    neighbors: wp.array2d(dtype=wp.int64),
    kernel_points: wp.array(dtype=Any),
    inv_sigma: Any,
    row0: int,
    m_block: int,
    out: wp.array3d(dtype=Any),
):
    """``out[i, h, m] = h_ijm`` for chunk row ``i`` (global row ``row0 + i``), its neighbour slot ``h`` and the
    kernel points of block ``b``; 0 for padding."""
    i, h, b = wp.tid()
    row = row0 + i
    j = int(neighbors[row, h])
    m0, m1 = channel_block(b, m_block, kernel_points.shape[0])
    zero = type(inv_sigma)(0.0)
    if j >= supports.shape[0]:
        for m in range(m0, m1):
            out[i, h, m] = zero
        return
    d = supports[j] - queries[row]
    for m in range(m0, m1):
        out[i, h, m] = wp.max(zero, type(inv_sigma)(1.0) - wp.length(d - kernel_points[m]) * inv_sigma)


@wp.kernel
def aggregate(
    neighbors: wp.array2d(dtype=wp.int64),
    features: wp.array2d(dtype=Any),
    weights: wp.array3d(dtype=Any),
    row0: int,
    c_block: int,
    out: wp.array3d(dtype=Any),
):
    """``out[i, m, c] = sum_h weights[i, h, m] f[j_h, c]`` (``weights`` from :func:`influence`; out zeroed)."""
    i, b = wp.tid()
    row = row0 + i
    c0, c1 = channel_block(b, c_block, features.shape[1])
    zero = features[0, 0] * type(features[0, 0])(0.0)
    if c1 - c0 == 1:  # one channel per thread: accumulate each kernel point in a register
        for m in range(weights.shape[2]):
            acc = zero
            for h in range(weights.shape[1]):
                w = weights[i, h, m]
                if w > zero:
                    acc += w * features[int(neighbors[row, h]), c0]
            out[i, m, c0] = acc
    else:
        for h in range(weights.shape[1]):
            for m in range(weights.shape[2]):
                w = weights[i, h, m]
                if w > zero:
                    j = int(neighbors[row, h])
                    for c in range(c0, c1):
                        out[i, m, c] += w * features[j, c]


@wp.kernel
def scatter_features(
    neighbors: wp.array2d(dtype=wp.int64),
    grad_agg: wp.array3d(dtype=Any),
    weights: wp.array3d(dtype=Any),
    row0: int,
    c_block: int,
    grad_features: wp.array2d(dtype=Any),
):
    """Adjoint of :func:`aggregate` w.r.t. the features: ``dF[j_h, c] += sum_m weights[i, h, m] dA[i, m, c]``."""
    i, b = wp.tid()
    row = row0 + i
    c0, c1 = channel_block(b, c_block, grad_features.shape[1])
    zero = grad_agg[0, 0, 0] * type(grad_agg[0, 0, 0])(0.0)
    for h in range(weights.shape[1]):
        j = int(neighbors[row, h])
        if j >= grad_features.shape[0]:
            continue
        if c1 - c0 == 1:
            acc = zero
            for m in range(weights.shape[2]):
                acc += weights[i, h, m] * grad_agg[i, m, c0]
            if acc != zero:
                wp.atomic_add(grad_features, j, c0, acc)
        else:
            for m in range(weights.shape[2]):
                w = weights[i, h, m]
                if w > zero:
                    for c in range(c0, c1):
                        wp.atomic_add(grad_features, j, c, w * grad_agg[i, m, c])


@wp.kernel
def scatter_points(
    queries: wp.array(dtype=Any),
    supports: wp.array(dtype=Any),
    neighbors: wp.array2d(dtype=wp.int64),
    features: wp.array2d(dtype=Any),
    grad_agg: wp.array3d(dtype=Any),
    kernel_points: wp.array(dtype=Any),
    inv_sigma: Any,
    row0: int,
    grad_queries: wp.array(dtype=Any),
    grad_supports: wp.array(dtype=Any),
):
    """Adjoint w.r.t. the coordinates, one thread per chunk row: with ``e = (s_j - q_i) - k_m`` and
    ``g = sum_c dA[i, m, c] f[j, c]``, ``dL/ds_j += -g e / (sigma |e|)`` and ``dL/dq_i`` gets the opposite.
    The influence is not differentiable where ``|e| = 0`` or ``|e| = sigma``; there the gradient is 0."""
    i = wp.tid()
    row = row0 + i
    n = supports.shape[0]
    one = type(inv_sigma)(1.0)
    zero = type(inv_sigma)(0.0)
    q = queries[row]
    gq = q * zero
    for h in range(neighbors.shape[1]):
        j = int(neighbors[row, h])
        if j >= n:
            continue
        d = supports[j] - q
        for m in range(kernel_points.shape[0]):
            e = d - kernel_points[m]
            r = wp.length(e)
            if one - r * inv_sigma > zero and r > zero:
                g = zero
                for c in range(features.shape[1]):
                    g += grad_agg[i, m, c] * features[j, c]
                gd = e * (-g * inv_sigma / r)
                wp.atomic_add(grad_supports, j, gd)
                gq = gq - gd
    grad_queries[row] = gq


POINT_CAPACITY = 16  # kernel points a thread of :func:`channel_kernels` keeps in registers (KPConv's 15 fit)


class ChannelKernels(NamedTuple):
    """One channel a thread, ``K <= POINT_CAPACITY`` sums in registers: ``aggregate`` and ``scatter_features``
    with :func:`aggregate`'s and :func:`scatter_features`'s results (``c_block = 1``), launched over
    ``(rows, C)``."""

    aggregate: wp.Kernel
    scatter_features: wp.Kernel


def channel_kernels(scalar) -> ChannelKernels:
    """The :class:`ChannelKernels` of ``scalar`` (``wp.float32`` or ``wp.float64``)."""
    Sums = wp.types.vector(length=POINT_CAPACITY, dtype=scalar)

    @wp.kernel
    def aggregate_channel(neighbors: wp.array2d(dtype=wp.int64), features: wp.array2d(dtype=scalar),
                          weights: wp.array3d(dtype=scalar), row0: int, out: wp.array3d(dtype=scalar)):
        """``out[i, m, c] = sum_h weights[i, h, m] f[j_h, c]``, every kernel point's sum in a register."""
        i, c = wp.tid()
        row = row0 + i
        k = weights.shape[2]
        zero = scalar(0.0)
        acc = Sums()
        for h in range(weights.shape[1]):
            j = int(neighbors[row, h])
            if j < features.shape[0]:
                f = features[j, c]
                for m in range(POINT_CAPACITY):
                    if m < k:
                        w = weights[i, h, m]
                        if w > zero:
                            acc[m] = acc[m] + w * f
        for m in range(POINT_CAPACITY):
            if m < k:
                out[i, m, c] = acc[m]

    @wp.kernel
    def scatter_channel(neighbors: wp.array2d(dtype=wp.int64), grad_agg: wp.array3d(dtype=scalar),
                        weights: wp.array3d(dtype=scalar), row0: int, grad_features: wp.array2d(dtype=scalar)):
        """``dF[j_h, c] += sum_m weights[i, h, m] dA[i, m, c]``, the row's ``dA[i, :, c]`` read once."""
        i, c = wp.tid()
        row = row0 + i
        k = weights.shape[2]
        zero = scalar(0.0)
        g = Sums()
        for m in range(POINT_CAPACITY):
            if m < k:
                g[m] = grad_agg[i, m, c]
        for h in range(weights.shape[1]):
            j = int(neighbors[row, h])
            if j < grad_features.shape[0]:
                acc = zero
                for m in range(POINT_CAPACITY):
                    if m < k:
                        acc += weights[i, h, m] * g[m]
                if acc != zero:
                    wp.atomic_add(grad_features, j, c, acc)

    return ChannelKernels(aggregate_channel, scatter_channel)


CHANNEL_KERNELS = {scalar: channel_kernels(scalar) for scalar in (wp.float32, wp.float64)}


class Overloads(NamedTuple):
    """The kernels of one scalar type, concrete: a launch of one skips the generic kernel's type inference."""

    influence: wp.Kernel
    aggregate: wp.Kernel
    scatter_features: wp.Kernel
    scatter_points: wp.Kernel


def _declare_overloads() -> dict:
    overloads = {}
    for scalar, vec in ((wp.float32, wp.vec3f), (wp.float64, wp.vec3d)):
        points, rows = wp.array(dtype=vec), wp.array2d(dtype=wp.int64)
        feats, agg = wp.array2d(dtype=scalar), wp.array3d(dtype=scalar)
        overloads[scalar] = Overloads(
            wp.overload(influence, {"queries": points, "supports": points, "neighbors": rows, "kernel_points": points,
                                    "inv_sigma": scalar, "row0": int, "m_block": int, "out": agg}),
            wp.overload(aggregate, {"neighbors": rows, "features": feats, "weights": agg, "row0": int, "c_block": int,
                                    "out": agg}),
            wp.overload(scatter_features, {"neighbors": rows, "grad_agg": agg, "weights": agg, "row0": int,
                                           "c_block": int, "grad_features": feats}),
            wp.overload(scatter_points, {"queries": points, "supports": points, "neighbors": rows, "features": feats,
                                         "grad_agg": agg, "kernel_points": points, "inv_sigma": scalar, "row0": int,
                                         "grad_queries": points, "grad_supports": points}))
    return overloads


OVERLOADS = _declare_overloads()  # by scalar type (wp.float32, wp.float64)
