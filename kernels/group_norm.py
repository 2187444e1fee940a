"""GroupNorm of padded samples over their real rows (TCKDD's graphed pass at fixed level capacities).

``x [S·R, C]`` holds ``S`` samples of ``R`` rows, the first ``count`` rows of each real, the rest padding. A group's
mean and biased variance are taken over its ``C / G`` channels of the real rows of its sample, as ``nn.GroupNorm``
takes them over an unpadded sample: the sums of ``x`` and ``x²`` in float64 (atomics over row chunks), then one
thread a group makes ``(mean, 1 / sqrt(var + eps))``, then every element is normalised (padding rows too: they come
out finite and are not used). Four nodes in a graph where the composition of torch ops took twelve passes over ``x``.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

CHUNK = 64  # rows a thread sums


@wp.kernel
def group_sums(x: wp.array2d(dtype=float), count: wp.array(dtype=wp.int64), rows: int, group_size: int,
               sums: wp.array3d(dtype=wp.float64)):
    """Thread ``(s, k, c)``: the sums of ``x`` and ``x²`` over channel ``c`` of the real rows ``k·CHUNK …`` of
    sample ``s``, added into ``sums[s, c / group_size]`` (zeroed)."""
    s, k, c = wp.tid()
    end = wp.min(int(count[0]), wp.min(rows, (k + 1) * CHUNK))
    total = wp.float64(0.0)
    squares = wp.float64(0.0)
    for r in range(k * CHUNK, end):
        v = wp.float64(x[s * rows + r, c])
        total += v
        squares += v * v
    if end > k * CHUNK:
        g = c // group_size
        wp.atomic_add(sums, s, g, 0, total)
        wp.atomic_add(sums, s, g, 1, squares)


@wp.kernel
def group_stats(sums: wp.array3d(dtype=wp.float64), count: wp.array(dtype=wp.int64), group_size: int, eps: float,
                stats: wp.array3d(dtype=float)):
    """Thread ``(s, g)``: the group's mean and ``1 / sqrt(var + eps)`` from its sums (biased variance)."""
    s, g = wp.tid()
    n = wp.float64(wp.max(count[0], wp.int64(1)) * wp.int64(group_size))
    mean = sums[s, g, 0] / n
    variance = wp.max(sums[s, g, 1] / n - mean * mean, wp.float64(0.0))
    stats[s, g, 0] = float(mean)
    stats[s, g, 1] = float(wp.float64(1.0) / wp.sqrt(variance + wp.float64(eps)))


@wp.kernel
def normalize(x: wp.array2d(dtype=float), stats: wp.array3d(dtype=float), rows: int, group_size: int,
              weight: wp.array(dtype=float), bias: wp.array(dtype=float), y: wp.array2d(dtype=float)):
    """``y = (x − mean)·rstd·weight + bias`` of each element by its sample's group (``weight`` / ``bias`` empty:
    no affine)."""
    i, c = wp.tid()
    s = i // rows
    g = c // group_size
    v = (x[i, c] - stats[s, g, 0]) * stats[s, g, 1]
    if weight.shape[0] > 0:
        v = v * weight[c] + bias[c]
    y[i, c] = v
