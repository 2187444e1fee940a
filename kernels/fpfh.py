"""Fast Point Feature Histograms (Rusu et al. 2009) in Open3D's formulation, float64.

``spfh``: per point, the histogram (3 × 11 bins, each block summing to 100) of the Darboux-frame pair
features ``(α, φ, θ)`` to its neighbours. ``fpfh``: the point's SPFH plus the neighbours' SPFHs weighted by
``1 / squared distance``, each 11-bin block normalised to 100 (a thread a point and block). Neighbour rows are
sorted by distance and padded with ``len(points)``; their first entry is taken to be the point itself and skipped
(as Open3D).
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

BINS = 11
BLOCKS = 3  # features (α, φ, θ), a block of BINS each
FEATURES = BLOCKS * BINS
Block = wp.types.vector(length=BINS, dtype=wp.float64)  # one feature's bins


@wp.func
def pair_features(p1: wp.vec3d, n1: wp.vec3d, p2: wp.vec3d, n2: wp.vec3d) -> wp.vec3d:
    """``(α, φ, θ)`` of a point pair: zeros for coincident points or a degenerate frame."""
    zero = wp.vec3d()
    d = p2 - p1
    dist = wp.length(d)
    if dist == wp.float64(0.0):
        return zero
    a1 = wp.dot(n1, d) / dist
    a2 = wp.dot(n2, d) / dist
    u = n1
    other = n2
    phi = a1
    if wp.abs(a1) < wp.abs(a2):  # Open3D's acos(|a1|) > acos(|a2|): acos is decreasing
        u = n2
        other = n1
        d = -d
        phi = -a2
    v = wp.cross(d, u)
    v_norm = wp.length(v)
    if v_norm == wp.float64(0.0):
        return zero
    v = v / v_norm
    w = wp.cross(u, v)
    return wp.vec3d(wp.atan2(wp.dot(w, other), wp.dot(u, other)), wp.dot(v, other), phi)


@wp.func
def bin_of(value: wp.float64, low: wp.float64, width: wp.float64) -> int:
    b = int(wp.floor(wp.float64(BINS) * (value - low) / width))
    return wp.clamp(b, 0, BINS - 1)


@wp.func
def real_neighbors(i: int, neighbors: wp.array2d(dtype=wp.int64), n_points: wp.int64) -> int:
    """Row ``i``'s number of real (non-padding) neighbours."""
    count = int(0)
    for h in range(neighbors.shape[1]):
        if neighbors[i, h] < n_points:
            count += 1
    return count


@wp.kernel
def spfh(
    points: wp.array(dtype=wp.vec3d),
    normals: wp.array(dtype=wp.vec3d),
    neighbors: wp.array2d(dtype=wp.int64),
    out: wp.array2d(dtype=wp.float64),
):
    i = wp.tid()
    n_points = wp.int64(points.shape[0])
    for b in range(FEATURES):
        out[i, b] = wp.float64(0.0)
    count = real_neighbors(i, neighbors, n_points)
    if count < 2:
        return
    increment = wp.float64(100.0) / wp.float64(count - 1)
    pi = wp.float64(wp.pi)
    for h in range(1, neighbors.shape[1]):
        j = neighbors[i, h]
        if j < n_points:
            f = pair_features(points[i], normals[i], points[j], normals[j])
            b0 = bin_of(f[0], -pi, wp.float64(2.0) * pi)
            b1 = bin_of(f[1], wp.float64(-1.0), wp.float64(2.0))
            b2 = bin_of(f[2], wp.float64(-1.0), wp.float64(2.0))
            out[i, b0] = out[i, b0] + increment
            out[i, BINS + b1] = out[i, BINS + b1] + increment
            out[i, 2 * BINS + b2] = out[i, 2 * BINS + b2] + increment


@wp.kernel
def fpfh(
    points: wp.array(dtype=wp.vec3d),
    neighbors: wp.array2d(dtype=wp.int64),
    spfh: wp.array2d(dtype=wp.float64),
    out: wp.array2d(dtype=wp.float64),
):
    """Thread ``(i, c)``: block ``c`` (``BINS`` bins) of point ``i``'s FPFH, summed in registers and written once
    (a thread a point would add into its row in memory, ``FEATURES`` scattered writes a neighbour)."""
    i, c = wp.tid()
    n_points = wp.int64(points.shape[0])
    zero = wp.float64(0.0)
    block = Block()
    if real_neighbors(i, neighbors, n_points) >= 2:
        for h in range(1, neighbors.shape[1]):
            j = neighbors[i, h]
            if j < n_points:
                d2 = wp.length_sq(points[j] - points[i])
                if d2 > zero:
                    w = wp.float64(1.0) / d2
                    for k in range(BINS):
                        block[k] = block[k] + spfh[j, c * BINS + k] * w
        total = zero
        for k in range(BINS):
            total += block[k]
        scale = zero
        if total != zero:
            scale = wp.float64(100.0) / total
        for k in range(BINS):
            block[k] = block[k] * scale + spfh[i, c * BINS + k]
    for k in range(BINS):
        out[i, c * BINS + k] = block[k]
