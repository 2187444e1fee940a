"""Kernels of many odometries stepping together: one launch per stage over every drive.

The drives' clouds are stacked; ``drive[i]`` is the drive of stacked point ``i`` and ``starts[d]`` the first row
of drive ``d`` (``starts[N]`` the total). Each drive keeps its own tables and run buffers, passed as arrays of
the single-drive structs (:class:`~.preprocess.Deskew`, :class:`~.voxel_hash.FirstPoints`,
:class:`~.voxel_map.VoxelTable`, :class:`~.gauss_newton.GaussNewtonRun`), and every kernel applies the
single-drive kernel's per-point (per-slot, per-run) function to its drive's struct: a drive's results are the
single kernel's. Kernels over tables run ``(N, largest capacity)`` threads; those beyond a drive's capacity return.
"""

import warp as wp

from .gauss_newton import GaussNewtonRun, StopRule, running, step_run
from .normal_equations import clear, flush
from .preprocess import Deskew, crop_deskew_point, table_pose, voxelize_first
from .voxel_hash import FirstPoints, is_first, local_key
from .voxel_map import (
    InsertRule,
    PairRule,
    SearchCache,
    VoxelTable,
    fit_surfel,
    insert_run,
    map_sums,
    remove_if_far,
)

wp.set_module_options({"enable_backward": False})


# -- the sweep pass --------------------------------------------------------------------------------------------
@wp.kernel
def stamp_ranges(drive: wp.array(dtype=wp.int32), deskews: wp.array(dtype=Deskew)):
    """Each deskewed drive's ``bounds = (min, max)`` of its stamps (``bounds`` start at ``(+inf, −inf)``)."""
    i = wp.tid()
    deskew = deskews[drive[i]]
    if deskew.stamps.shape[0] > 0:
        wp.atomic_min(deskew.bounds, 0, deskew.stamps[i])
        wp.atomic_max(deskew.bounds, 1, deskew.stamps[i])


@wp.kernel
def sweep_tables(rho: wp.array(dtype=wp.vec3d), phi: wp.array(dtype=wp.vec3d), deskews: wp.array(dtype=Deskew)):
    """Entry ``k`` of each deskewed drive's pose table, of its sweep motion ``ξ = (rho, phi)``."""
    d, k = wp.tid()
    deskew = deskews[d]
    if deskew.stamps.shape[0] > 0:
        table_pose(k, rho[d], phi[d], deskew)


@wp.kernel
def crop_deskew_voxelize(
    points: wp.array(dtype=wp.vec3),
    drive: wp.array(dtype=wp.int32),
    min_range: float,
    max_range: float,
    deskews: wp.array(dtype=Deskew),
    voxel: wp.float64,
    stages_a: wp.array(dtype=FirstPoints),
    out: wp.array(dtype=wp.vec3),
):
    """The single pass's crop, deskew and stage-A hashing of each point, in its drive's tables."""
    i = wp.tid()
    d = drive[i]
    crop_deskew_point(i, points, min_range, max_range, deskews[d], voxel, stages_a[d], out)


@wp.kernel
def voxelize_firsts(
    drive: wp.array(dtype=wp.int32),
    stages_a: wp.array(dtype=FirstPoints),
    points: wp.array(dtype=wp.vec3),
    voxel: wp.float64,
    stages_b: wp.array(dtype=FirstPoints),
    flags: wp.array2d(dtype=wp.int32),
):
    """Stage B of each drive over its stage-A points; ``flags[0]``: kept, ``flags[1]``: stage-A point."""
    i = wp.tid()
    d = drive[i]
    voxelize_first(i, stages_a[d], points, voxel, stages_b[d], flags)


@wp.kernel
def mark_stage_b(drive: wp.array(dtype=wp.int32), stages_b: wp.array(dtype=FirstPoints),
                 flags: wp.array2d(dtype=wp.int32)):
    """``flags[2]``: stage-B point of its drive."""
    i = wp.tid()
    flags[2, i] = wp.where(is_first(stages_b[drive[i]], i), 1, 0)


# -- the voxel maps ------------------------------------------------------------------------------------------
@wp.kernel
def insert_keys(
    points: wp.array(dtype=wp.vec3),
    drive: wp.array(dtype=wp.int32),
    transforms: wp.array(dtype=wp.mat44d),
    voxel: wp.float64,
    moved: wp.array(dtype=wp.vec3),
    keys: wp.array(dtype=wp.int64),
):
    """Each point moved by its drive's transform (``moved``) and its voxel key (``EMPTY`` beyond the keys'
    range)."""
    i = wp.tid()
    p = wp.vec3(wp.transform_point(transforms[drive[i]], wp.vec3d(points[i])))
    moved[i] = p
    keys[i] = local_key(p, voxel)


@wp.kernel
def insert_runs(
    keys: wp.array(dtype=wp.int64),
    order: wp.array(dtype=wp.int64),
    drive: wp.array(dtype=wp.int32),
    starts: wp.array(dtype=wp.int32),
    moved: wp.array(dtype=wp.vec3),
    uncertainty: wp.array(dtype=wp.float32),
    tables: wp.array(dtype=VoxelTable),
    rules: wp.array(dtype=InsertRule),
    refused: wp.array(dtype=wp.int32),
):
    """The single map's run insert, per drive: ``keys`` sorted by drive, then stably by key (``order[r]``: the
    stacked point at sorted row ``r``), so drive ``d``'s rows are ``[starts[d], starts[d + 1])``."""
    r = wp.tid()
    d = drive[int(order[r])]
    insert_run(r, starts[d], starts[d + 1], keys, order, moved, uncertainty, tables[d], rules[d], refused)


@wp.kernel
def fit_surfels(tables: wp.array(dtype=VoxelTable), min_points: int, tolerance: wp.float64,
                min_spread2: wp.float64):
    """The single map's surfel fit on every slot of every drive's table."""
    d, s = wp.tid()
    table = tables[d]
    if s < table.keys.shape[0]:
        fit_surfel(table, s, min_points, tolerance, min_spread2)


@wp.kernel
def remove_far(tables: wp.array(dtype=VoxelTable), voxel: wp.float64, positions: wp.array(dtype=wp.vec3d),
               max_range: wp.float64):
    """Tombstone every voxel farther than ``max_range`` from its drive's position (local coordinates)."""
    d, s = wp.tid()
    table = tables[d]
    if s < table.keys.shape[0]:
        remove_if_far(table, s, voxel, positions[d], max_range)


@wp.kernel
def table_stats(tables: wp.array(dtype=VoxelTable), stats: wp.array2d(dtype=wp.int32)):
    """``stats[d] = (live voxels, claimed slots)`` of drive ``d``'s table (``stats`` zeroed)."""
    d, s = wp.tid()
    table = tables[d]
    if s < table.keys.shape[0]:
        if table.keys[s] >= wp.int64(0):
            wp.atomic_add(stats, d, 0, 1)
        if s == 0:
            stats[d, 1] = table.used[0]


# -- Gauss-Newton --------------------------------------------------------------------------------------------
@wp.kernel
def icp_systems(
    source: wp.array(dtype=wp.vec3),
    starts: wp.array(dtype=wp.int32),
    voxel: wp.float64,
    tables: wp.array(dtype=VoxelTable),
    cache: SearchCache,
    rules: wp.array(dtype=PairRule),
    stride: int,
    runs: wp.array(dtype=GaussNewtonRun),
):
    """Drive ``d``'s scan-to-map normal equations into ``runs[d]``, as the single ``icp_system``: thread ``t`` of
    the drive takes its rows ``starts[d] + t, + stride, …``; the stacked ``cache`` (empty: none) is indexed by
    stacked row. Nothing is done for a drive whose run has stopped."""
    d, t = wp.tid()
    run = runs[d]
    if not running(run):
        return
    H, g, chi2, pairs = map_sums(source, starts[d] + t, starts[d + 1], stride, run.transform[0], voxel, tables[d],
                                 cache, rules[d])
    flush(H, g, chi2, pairs, run.system, wp.tid())


@wp.kernel
def gauss_newton_steps(runs: wp.array(dtype=GaussNewtonRun), rule: StopRule):
    """One thread per drive: the single run's step."""
    step_run(runs[wp.tid()], rule)


@wp.func
def start_run(run: GaussNewtonRun, start: wp.mat44d):
    """``run`` starts at ``start``: RUNNING, no steps, sums zero."""
    run.transform[0] = start
    for i in range(3):
        run.state[i] = 0
    clear(run.system, 0)


@wp.kernel
def start_runs(runs: wp.array(dtype=GaussNewtonRun), supports: wp.array(dtype=GaussNewtonRun),
               starts: wp.array(dtype=wp.mat44d), active: wp.array(dtype=wp.int32)):
    """Thread ``d``: run ``d`` and its support run (``supports[d]``: its own sums and state, run ``d``'s transform;
    the run itself when there is none) start at ``starts[d]``; ``active[0]`` set (the condition of the batch's
    captured loop)."""
    d = wp.tid()
    start_run(supports[d], starts[d])
    start_run(runs[d], starts[d])
    active[0] = 1


@wp.kernel
def any_running(runs: wp.array(dtype=GaussNewtonRun), active: wp.array(dtype=wp.int32)):
    """One thread: ``active[0]`` is 1 while any of ``runs`` runs, else 0."""
    flag = int(0)
    for d in range(runs.shape[0]):
        if running(runs[d]):
            flag = 1
    active[0] = flag
