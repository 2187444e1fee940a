"""One pass over a LiDAR sweep for the odometry: range crop, deskew and two-stage first-point voxel subsampling.

Deskew moves each point to the end-of-sweep frame by ``exp((s − 1)·ξ)`` (``ξ`` the constant sweep motion, ``s``
the point's sweep fraction), interpolated linearly in a table of ``TABLE`` evenly spaced fractions (samples 1/1024
of a sweep apart: error ~``(|ξ|/1024)²``, far below float32 rounding for a sweep of metres), so each point costs a
lookup instead of an exponential. Stage A keeps, per voxel of edge ``v_a``, the lowest-index kept point; stage B
does the same with ``v_b`` over the stage-A points only (KISS-ICP's two-stage subsampling of the deskewed scan).
Voxels are hashed into first-point tables (``voxel_hash.FirstPoints``) by their keys around the sensor
(``voxel_hash.local_key``: ±2²⁰ voxels, which the crop keeps every point within, see ``structures/sweep.py``; a point
without a key is dropped as cropped); the tables are reused across frames.

The kernels run over a buffer's capacity and read the sweep's point count from ``count[0]``, so one captured graph
serves every sweep that fits: threads past the count flag nothing.
"""

import warp as wp

from .linalg import se3_exp
from .voxel_hash import EMPTY, FirstPoints, is_first, keep_first, local_key

wp.set_module_options({"enable_backward": False})

TABLE = 1025


@wp.struct
class Deskew:
    """Per-point ``stamps`` (empty: no deskew), their ``(min, max)`` in ``bounds``, the sweep motion ``ξ = (ρ, φ)``
    (``motion``, 6 values; the single sweep's table reads it there) and the table of ``TABLE`` poses
    ``exp((s − 1)·ξ)`` (``rotations``, ``translations``)."""

    stamps: wp.array(dtype=wp.float64)
    bounds: wp.array(dtype=wp.float64)
    motion: wp.array(dtype=wp.float64)
    rotations: wp.array(dtype=wp.mat33d)
    translations: wp.array(dtype=wp.vec3d)


@wp.func
def table_pose(k: int, rho: wp.vec3d, phi: wp.vec3d, deskew: Deskew):
    """Entry ``k`` of the table: the pose ``exp((s − 1)·ξ)`` at sweep fraction ``s = k / (TABLE − 1)``."""
    s = wp.float64(k) / wp.float64(deskew.rotations.shape[0] - 1)
    a = s - wp.float64(1.0)
    R, t = se3_exp(a * rho, a * phi)
    deskew.rotations[k] = R
    deskew.translations[k] = t


@wp.kernel
def sweep_table(deskew: Deskew):
    """Entry ``k``: :func:`table_pose` of the motion in ``deskew.motion``; entry 0 also resets the stamps' bounds for
    :func:`stamp_range`."""
    k = wp.tid()
    if k == 0:
        deskew.bounds[0] = wp.float64(wp.inf)
        deskew.bounds[1] = -wp.float64(wp.inf)
    xi = deskew.motion
    table_pose(k, wp.vec3d(xi[0], xi[1], xi[2]), wp.vec3d(xi[3], xi[4], xi[5]), deskew)


@wp.func
def deskew_interpolated(p: wp.vec3, s: wp.float64, deskew: Deskew) -> wp.vec3:
    """``p`` moved to the end-of-sweep frame by the table pose at fraction ``s`` (clamped to ``[0, 1]``)."""
    last = deskew.rotations.shape[0] - 1
    f = wp.clamp(s, wp.float64(0.0), wp.float64(1.0)) * wp.float64(last)
    if not (f >= wp.float64(0.0)):  # NaN (stamps whose span overflows): the end of the sweep, inside the table
        f = wp.float64(last)
    k = wp.min(int(wp.floor(f)), last - 1)
    w = f - wp.float64(k)
    R = deskew.rotations[k] * (wp.float64(1.0) - w) + deskew.rotations[k + 1] * w
    t = deskew.translations[k] * (wp.float64(1.0) - w) + deskew.translations[k + 1] * w
    return wp.vec3(R * wp.vec3d(p) + t)


@wp.kernel
def stamp_range(deskew: Deskew, count: wp.array(dtype=wp.int32)):
    """``bounds = (min, max)`` of the first ``count[0]`` finite stamps (``bounds`` starts at ``(+inf, −inf)``)."""
    i = wp.tid()
    if i >= count[0] or not wp.isfinite(deskew.stamps[i]):
        return
    wp.atomic_min(deskew.bounds, 0, deskew.stamps[i])
    wp.atomic_max(deskew.bounds, 1, deskew.stamps[i])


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


@wp.func
def crop_deskew_point(
    i: int,
    points: wp.array(dtype=wp.vec3),
    min_range: float,
    max_range: float,
    deskew: Deskew,
    voxel: wp.float64,
    stage_a: FirstPoints,
    out: wp.array(dtype=wp.vec3),
):
    """Point ``i`` of :func:`crop_deskew_voxelize`."""
    p = points[i]
    r = wp.length(p)
    stage_a.slot[i] = -1
    if r < min_range or r > max_range:
        return
    if deskew.stamps.shape[0] > 0:
        p = deskew_interpolated(p, sweep_fraction(deskew.stamps[i], deskew.bounds[0], deskew.bounds[1]), deskew)
    out[i] = p
    key = local_key(p, voxel)
    if key != EMPTY:
        keep_first(stage_a, i, key)


@wp.kernel
def crop_deskew_voxelize(
    points: wp.array(dtype=wp.vec3),
    count: wp.array(dtype=wp.int32),
    min_range: float,
    max_range: float,
    deskew: Deskew,
    voxel: wp.float64,
    stage_a: FirstPoints,
    out: wp.array(dtype=wp.vec3),
    nonfinite: wp.array(dtype=wp.int32),
):
    """Crop to ``[min_range, max_range]`` (sensor frame), deskew when stamps are given, write the point to ``out``
    and hash each kept point into its stage-A voxel (``stage_a.slot``: -1 where cropped, and past the count). A
    point with a NaN or inf coordinate (or stamp) is counted in ``nonfinite[0]`` (``[1]``) and cropped."""
    i = wp.tid()
    if i >= count[0]:
        stage_a.slot[i] = -1
        return
    bad = wp.where(wp.isfinite(points[i]), -1, 0)  # the counter to add to
    if bad < 0 and deskew.stamps.shape[0] > 0:
        if not wp.isfinite(deskew.stamps[i]):
            bad = 1
    if bad >= 0:
        wp.atomic_add(nonfinite, bad, 1)
        stage_a.slot[i] = -1
        return
    crop_deskew_point(i, points, min_range, max_range, deskew, voxel, stage_a, out)


@wp.func
def voxelize_first(
    i: int,
    stage_a: FirstPoints,
    points: wp.array(dtype=wp.vec3),
    voxel: wp.float64,
    stage_b: FirstPoints,
    flags: wp.array2d(dtype=wp.int32),
):
    """Point ``i`` of :func:`voxelize_firsts`."""
    stage_b.slot[i] = -1
    flags[0, i] = wp.where(stage_a.slot[i] >= 0, 1, 0)
    flags[1, i] = 0
    if not is_first(stage_a, i):
        return
    flags[1, i] = 1
    key = local_key(points[i], voxel)
    if key != EMPTY:
        keep_first(stage_b, i, key)


@wp.kernel
def voxelize_firsts(
    stage_a: FirstPoints,
    points: wp.array(dtype=wp.vec3),
    voxel: wp.float64,
    stage_b: FirstPoints,
    flags: wp.array2d(dtype=wp.int32),
):
    """Stage B over the stage-A points; ``flags[0]``: kept, ``flags[1]``: stage-A point."""
    voxelize_first(wp.tid(), stage_a, points, voxel, stage_b, flags)


@wp.kernel
def mark_stage_b(stage_b: FirstPoints, flags: wp.array2d(dtype=wp.int32)):
    """``flags[2]``: stage-B point."""
    i = wp.tid()
    flags[2, i] = wp.where(is_first(stage_b, i), 1, 0)


@wp.struct
class Levels:
    """Per level (0: cropped scan, 1: stage A, 2: stage B) and point: ``flags`` (1: at that level), ``ranks``
    (their exclusive prefix sums: the output row) and the three ``counts``."""

    flags: wp.array2d(dtype=wp.int32)
    ranks: wp.array2d(dtype=wp.int32)
    counts: wp.array(dtype=wp.int32)


@wp.kernel
def compact(points: wp.array(dtype=wp.vec3), levels: Levels, out: wp.array(dtype=wp.vec3)):
    """``out`` gathers the points flagged at each level in index order, the levels one after another from the
    last (stage B's rows first, at row 0; then stage A's, then the scan's); the last thread writes the three
    counts."""
    i = wp.tid()
    last = points.shape[0] - 1
    start = int(0)
    for lv in range(3):
        level = 2 - lv
        if levels.flags[level, i] != 0:
            out[start + levels.ranks[level, i]] = points[i]
        start += levels.ranks[level, last] + levels.flags[level, last]
    if i == last:
        for level in range(3):
            levels.counts[level] = levels.ranks[level, i] + levels.flags[level, i]
