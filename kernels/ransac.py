"""RANSAC over correspondences: one thread per hypothesis.

``hypothesize`` draws ``sample_size`` distinct correspondences with a counter-based generator
(``wp.rand_init(seed, hypothesis)``, so a hypothesis is the same on every device), rejects samples whose
edge lengths disagree between the clouds, and fits a rigid transform by Kabsch in float64.
``score`` counts, per hypothesis, the correspondences within the inlier threshold (float32).
``refine`` refits the best hypothesis on its inliers, every round in one block (no host read between).
"""

import warp as wp

from .linalg import kabsch_rotation, kabsch_singular_values

wp.set_module_options({"enable_backward": False})

MAX_REDRAWS = 64  # random redraws of a duplicate sample index before taking the next free one (keeps the loop bounded)
DEGENERATE_RATIO = 1.0e-9  # second singular value / first below this: collinear or coincident sample


@wp.func
def drawn(samples: wp.array2d(dtype=wp.int32), h: int, k: int, j: int) -> bool:
    """Whether index ``j`` is among the first ``k`` of hypothesis ``h``'s sample."""
    for m in range(k):
        if samples[h, m] == j:
            return True
    return False


@wp.func
def edges_consistent(
    h: int, size: int, samples: wp.array2d(dtype=wp.int32),
    src: wp.array(dtype=wp.vec3d), tgt: wp.array(dtype=wp.vec3d), ratio: wp.float64,
) -> bool:
    """Every pair of the sample has similar lengths in both clouds (Open3D's edge-length checker)."""
    for a in range(size):
        for b in range(a + 1, size):
            i = samples[h, a]
            j = samples[h, b]
            ds = wp.length(src[i] - src[j])
            dt = wp.length(tgt[i] - tgt[j])
            if ds < dt * ratio or dt < ds * ratio:
                return False
    return True


@wp.kernel
def hypothesize(
    seed: int,
    sample_size: int,
    edge_ratio: wp.float64,
    src: wp.array(dtype=wp.vec3d),
    tgt: wp.array(dtype=wp.vec3d),
    samples: wp.array2d(dtype=wp.int32),
    rotations: wp.array(dtype=wp.mat33d),
    translations: wp.array(dtype=wp.vec3d),
    valid: wp.array(dtype=wp.int32),
):
    h = wp.tid()
    state = wp.rand_init(seed, h)
    n = src.shape[0]
    for k in range(sample_size):
        # distinct indices (the caller guarantees n >= sample_size): a few redraws, then the next free index
        j = wp.randi(state, 0, n)
        for attempt in range(MAX_REDRAWS + n):
            if not drawn(samples, h, k, j):
                break
            if attempt < MAX_REDRAWS:
                j = wp.randi(state, 0, n)
            else:
                j = (j + 1) % n
        samples[h, k] = j
    valid[h] = 0
    if not edges_consistent(h, sample_size, samples, src, tgt, edge_ratio):
        return
    inv = wp.float64(1.0) / wp.float64(sample_size)
    cs = wp.vec3d()
    ct = wp.vec3d()
    for k in range(sample_size):
        cs += src[samples[h, k]]
        ct += tgt[samples[h, k]]
    cs = cs * inv
    ct = ct * inv
    H = wp.mat33d()
    for k in range(sample_size):
        H += wp.outer(src[samples[h, k]] - cs, tgt[samples[h, k]] - ct)
    sigma = kabsch_singular_values(H)
    if sigma[1] <= wp.float64(DEGENERATE_RATIO) * sigma[0]:
        return
    R = kabsch_rotation(H)
    rotations[h] = R
    translations[h] = ct - R * cs
    valid[h] = 1


@wp.kernel
def score(
    rotations: wp.array(dtype=wp.mat33d),
    translations: wp.array(dtype=wp.vec3d),
    valid: wp.array(dtype=wp.int32),
    src: wp.array(dtype=wp.vec3f),
    tgt: wp.array(dtype=wp.vec3f),
    threshold2: float,
    counts: wp.array(dtype=wp.int32),
):
    """``counts[h]`` = correspondences with ``|R p + t − q|² < threshold²`` (0 for rejected hypotheses)."""
    h = wp.tid()
    if valid[h] == 0:
        counts[h] = 0
        return
    R = wp.mat33f(rotations[h])
    t = wp.vec3f(translations[h])
    n = int(0)
    for i in range(src.shape[0]):
        if wp.length_sq(R * src[i] + t - tgt[i]) < threshold2:
            n += 1
    counts[h] = n


REFINE_BLOCK_DIM = 256  # the refinement's one block: the module's block (another size compiles the module again)


@wp.func
def residual2(T: wp.mat44d, p: wp.vec3d, q: wp.vec3d) -> wp.float64:
    """``|T·p − q|²`` in float64."""
    return wp.length_sq(wp.transform_point(T, p) - q)


@wp.func
def inlier_count(src: wp.array(dtype=wp.vec3d), tgt: wp.array(dtype=wp.vec3d), T: wp.mat44d, threshold2: wp.float64,
                 lane: int) -> int:
    """Over the block (every lane calls it and gets the total): the rows with ``|T·p − q|² < threshold²``."""
    n = int(0)
    for i in range(lane, src.shape[0], wp.block_dim()):
        if residual2(T, src[i], tgt[i]) < threshold2:
            n += 1
    return wp.tile_sum(wp.tile(n))[0]


@wp.func
def compared_inliers(src: wp.array(dtype=wp.vec3d), tgt: wp.array(dtype=wp.vec3d), T: wp.mat44d, candidate: wp.mat44d,
                     threshold2: wp.float64, lane: int):
    """Over the block, in one pass: the inliers of ``candidate`` and the rows that are inliers of exactly one of
    ``T`` and ``candidate``."""
    n = int(0)
    changed = int(0)
    for i in range(lane, src.shape[0], wp.block_dim()):
        inlier = residual2(candidate, src[i], tgt[i]) < threshold2
        if inlier:
            n += 1
        if inlier != (residual2(T, src[i], tgt[i]) < threshold2):
            changed += 1
    return wp.tile_sum(wp.tile(n))[0], wp.tile_sum(wp.tile(changed))[0]


@wp.func
def kabsch_fit(src: wp.array(dtype=wp.vec3d), tgt: wp.array(dtype=wp.vec3d), T: wp.mat44d, threshold2: wp.float64,
               lane: int) -> wp.mat44d:
    """Over the block: the least-squares rigid transform of the rows that are inliers of ``T`` (every row where
    ``threshold2`` is infinite), from their means and centred cross-covariance (Kabsch with Umeyama's sign)."""
    zero = wp.float64(0.0)
    s_sum = wp.vec3d()
    t_sum = wp.vec3d()
    n = int(0)
    for i in range(lane, src.shape[0], wp.block_dim()):
        if residual2(T, src[i], tgt[i]) < threshold2:
            s_sum += src[i]
            t_sum += tgt[i]
            n += 1
    count = wp.float64(wp.tile_sum(wp.tile(n))[0])
    s_mean = wp.tile_sum(wp.tile(s_sum, preserve_type=True))[0] / count
    t_mean = wp.tile_sum(wp.tile(t_sum, preserve_type=True))[0] / count
    cross = wp.mat33d()
    for i in range(lane, src.shape[0], wp.block_dim()):
        if residual2(T, src[i], tgt[i]) < threshold2:
            cross += wp.outer(src[i] - s_mean, tgt[i] - t_mean)
    R = kabsch_rotation(wp.tile_sum(wp.tile(cross, preserve_type=True))[0])
    t = t_mean - R * s_mean
    return wp.mat44d(
        R[0, 0], R[0, 1], R[0, 2], t[0],
        R[1, 0], R[1, 1], R[1, 2], t[1],
        R[2, 0], R[2, 1], R[2, 2], t[2],
        zero, zero, zero, wp.float64(1.0),
    )  # fmt: skip


@wp.kernel
def kabsch(src: wp.array(dtype=wp.vec3d), tgt: wp.array(dtype=wp.vec3d), transform: wp.array(dtype=wp.mat44d)):
    """One block: the Kabsch transform of every row (``transform[0]``)."""
    _, lane = wp.tid()
    T = kabsch_fit(src, tgt, wp.identity(4, dtype=wp.float64), wp.float64(wp.inf), lane)
    if lane == 0:
        transform[0] = T


@wp.kernel
def refine(src: wp.array(dtype=wp.vec3d), tgt: wp.array(dtype=wp.vec3d), start: wp.array(dtype=wp.mat44d),
           threshold2: wp.float64, iterations: int, transform: wp.array(dtype=wp.mat44d),
           inliers: wp.array(dtype=wp.bool), count: wp.array(dtype=wp.int32)):
    """One block: from ``start[0]``, up to ``iterations`` Kabsch refits on the inliers (at least 3), each accepted
    only when its inlier set is at least as large (else the loop stops), the loop stopping once the set is unchanged;
    the transform, its inlier mask and count out. Every lane computes the same totals, so the loop's tests agree."""
    _, lane = wp.tid()
    T = start[0]
    n = inlier_count(src, tgt, T, threshold2, lane)
    for _ in range(iterations):
        if n < 3:
            break
        candidate = kabsch_fit(src, tgt, T, threshold2, lane)
        candidate_n, changed = compared_inliers(src, tgt, T, candidate, threshold2, lane)
        if candidate_n < n:
            break
        T = candidate
        n = candidate_n
        if changed == 0:
            break
    for i in range(lane, src.shape[0], wp.block_dim()):
        inliers[i] = residual2(T, src[i], tgt[i]) < threshold2
    if lane == 0:
        transform[0] = T
        count[0] = n
