"""RANSAC over correspondences: one thread per hypothesis.

``hypothesize`` draws ``sample_size`` distinct correspondences with a counter-based generator
(``wp.rand_init(seed, hypothesis)``, so a hypothesis is the same on every device), rejects samples whose
edge lengths disagree between the clouds, and fits a rigid transform by Kabsch in float64.
``score`` counts, per hypothesis, the correspondences within the inlier threshold (float32).
``fit_moments`` turns the moments of a refined inlier set into a transform (one thread).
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


@wp.kernel
def fit_moments(
    src_mean: wp.array(dtype=wp.vec3d),
    tgt_mean: wp.array(dtype=wp.vec3d),
    cross_covariance: wp.array(dtype=wp.mat33d),
    transform: wp.array(dtype=wp.mat44d),
):
    """The Kabsch transform of centred moments (one thread)."""
    R = kabsch_rotation(cross_covariance[0])
    t = tgt_mean[0] - R * src_mean[0]
    transform[0] = wp.mat44d(
        R[0, 0], R[0, 1], R[0, 2], t[0],
        R[1, 0], R[1, 1], R[1, 2], t[1],
        R[2, 0], R[2, 1], R[2, 2], t[2],
        wp.float64(0.0), wp.float64(0.0), wp.float64(0.0), wp.float64(1.0),
    )
