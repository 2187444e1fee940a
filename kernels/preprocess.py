"""One pass over a LiDAR sweep for the odometry: range crop, deskew and two-stage first-point voxel subsampling.

Deskew moves each point to the end-of-sweep frame by ``exp((s − 1)·ξ)`` (``ξ`` the constant sweep motion, ``s``
the point's sweep fraction), interpolated linearly in a table of ``TABLE`` evenly spaced fractions (samples 1/1024
of a sweep apart: error ~``(|ξ|/1024)²``, far below float32 rounding for a sweep of metres), so each point costs a
lookup instead of an exponential. Stage A keeps, per voxel of edge ``v_a``, the lowest-index kept point; stage B
does the same with ``v_b`` over the stage-A points only (KISS-ICP's two-stage subsampling of the deskewed scan).
Voxels are hashed by open addressing on int64 keys packed around a fixed origin (``voxel_map.ORIGIN``: ±2²⁰
voxels around the sensor, which the crop keeps every point within, see ``odometry/preprocess.py``); the tables are
reused across frames.
"""

import warp as wp

from .linalg import se3_exp
from .subsample import claim_slot, pack_key, voxel_coord
from .voxel_map import ORIGIN

wp.set_module_options({"enable_backward": False})

TABLE = 1025


@wp.kernel
def sweep_table(rho: wp.vec3d, phi: wp.vec3d, rotations: wp.array(dtype=wp.mat33d),
                translations: wp.array(dtype=wp.vec3d)):
    """Entry ``k``: the pose ``exp((s − 1)·ξ)`` at sweep fraction ``s = k / (TABLE − 1)``."""
    k = wp.tid()
    s = wp.float64(k) / wp.float64(rotations.shape[0] - 1)
    a = s - wp.float64(1.0)
    R, t = se3_exp(a * rho, a * phi)
    rotations[k] = R
    translations[k] = t


@wp.func
def deskew_interpolated(p: wp.vec3, s: wp.float64, rotations: wp.array(dtype=wp.mat33d),
                        translations: wp.array(dtype=wp.vec3d)) -> wp.vec3:
    """``p`` moved to the end-of-sweep frame by the table pose at fraction ``s`` (clamped to ``[0, 1]``)."""
    last = rotations.shape[0] - 1
    f = wp.clamp(s, wp.float64(0.0), wp.float64(1.0)) * wp.float64(last)
    k = wp.min(int(wp.floor(f)), last - 1)
    w = f - wp.float64(k)
    R = rotations[k] * (wp.float64(1.0) - w) + rotations[k + 1] * w
    t = translations[k] * (wp.float64(1.0) - w) + translations[k + 1] * w
    return wp.vec3(R * wp.vec3d(p) + t)


@wp.kernel
def stamp_range(stamps: wp.array(dtype=wp.float64), out: wp.array(dtype=wp.float64)):
    """``out = (min, max)`` of the stamps (``out`` starts at ``(+inf, −inf)``)."""
    i = wp.tid()
    wp.atomic_min(out, 0, stamps[i])
    wp.atomic_max(out, 1, stamps[i])


@wp.func
def sweep_fraction(t: wp.float64, lo: wp.float64, hi: wp.float64) -> wp.float64:
    """Stamps already in ``[0, 1]`` spanning at least half of it are sweep fractions; others (seconds) are
    rescaled by their own range (a constant stamp maps to 1, the end of the sweep)."""
    one = wp.float64(1.0)
    span = hi - lo
    if lo >= wp.float64(0.0) and hi <= one and span >= wp.float64(0.5):
        return t
    if span > wp.float64(0.0):
        return (t - lo) / span
    return one


@wp.kernel
def crop_deskew_voxelize(
    points: wp.array(dtype=wp.vec3),
    stamps: wp.array(dtype=wp.float64),
    stamp_bounds: wp.array(dtype=wp.float64),
    rotations: wp.array(dtype=wp.mat33d),
    translations: wp.array(dtype=wp.vec3d),
    min_range: float,
    max_range: float,
    voxel: wp.float64,
    keys: wp.array(dtype=wp.int64),
    first: wp.array(dtype=wp.int32),
    out: wp.array(dtype=wp.vec3),
    slot: wp.array(dtype=wp.int32),
):
    """Crop to ``[min_range, max_range]`` (sensor frame), deskew when stamps are given (an empty array: no
    deskew), and record each kept point's stage-A voxel slot (-1: cropped) and the voxel's lowest point."""
    i = wp.tid()
    p = points[i]
    r = wp.length(p)
    if r < min_range or r > max_range:
        slot[i] = -1
        return
    if stamps.shape[0] > 0:
        p = deskew_interpolated(p, sweep_fraction(stamps[i], stamp_bounds[0], stamp_bounds[1]), rotations,
                                translations)
    out[i] = p
    k = claim_slot(keys, pack_key(voxel_coord(wp.vec3d(p), voxel), ORIGIN))
    slot[i] = k
    wp.atomic_min(first, k, i)


@wp.kernel
def voxelize_firsts(
    slot_a: wp.array(dtype=wp.int32),
    first_a: wp.array(dtype=wp.int32),
    points: wp.array(dtype=wp.vec3),
    voxel: wp.float64,
    keys: wp.array(dtype=wp.int64),
    first_b: wp.array(dtype=wp.int32),
    slot_b: wp.array(dtype=wp.int32),
    flags: wp.array2d(dtype=wp.int32),
):
    """Stage B over the stage-A points; ``flags[0]``: kept, ``flags[1]``: stage-A point."""
    i = wp.tid()
    s = slot_a[i]
    slot_b[i] = -1
    flags[0, i] = wp.where(s >= 0, 1, 0)
    flags[1, i] = 0
    if s < 0 or first_a[s] != i:
        return
    flags[1, i] = 1
    k = claim_slot(keys, pack_key(voxel_coord(wp.vec3d(points[i]), voxel), ORIGIN))
    slot_b[i] = k
    wp.atomic_min(first_b, k, i)


@wp.kernel
def mark_stage_b(slot_b: wp.array(dtype=wp.int32), first_b: wp.array(dtype=wp.int32),
                 flags: wp.array2d(dtype=wp.int32)):
    """``flags[2]``: stage-B point."""
    i = wp.tid()
    s = slot_b[i]
    flags[2, i] = wp.where(s >= 0 and first_b[s] == i, 1, 0)


@wp.kernel
def compact(
    points: wp.array(dtype=wp.vec3),
    flags: wp.array2d(dtype=wp.int32),
    ranks: wp.array2d(dtype=wp.int32),
    out: wp.array2d(dtype=wp.vec3),
    counts: wp.array(dtype=wp.int32),
):
    """Row ``l`` of ``out`` gathers the points flagged at level ``l`` in index order; the last thread writes the
    three counts."""
    i = wp.tid()
    for level in range(3):
        if flags[level, i] != 0:
            out[level, ranks[level, i]] = points[i]
    if i == points.shape[0] - 1:
        for level in range(3):
            counts[level] = ranks[level, i] + flags[level, i]
