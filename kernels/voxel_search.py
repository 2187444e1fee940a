"""Scan-to-map normal equations with each source point's search split over the threads of a block (CUDA).

In one thread a search's 27 voxels take 27 memory latencies one after the other; here block ``i`` serves source
point ``i``: lane ``l`` looks up voxels ``l, l + block_dim, …`` (one voxel a lane in a block of one warp), tile
reductions merge the lanes' answers into :func:`~.voxel_map.search`'s (on equal distances the first voxel met wins,
as there), and lane 0 pairs the point and adds it into the run's sums. A point whose cached answer stands looks up
nothing. A block of one thread (Warp's CPU default) merges the 27 voxels in order in its one lane: the same answer.
"""

import warp as wp

from .gauss_newton import GaussNewtonRun, running
from .normal_equations import add_pair, flush, no_pairs
from .voxel_map import (
    NEIGHBOURS,
    ScanSource,
    SearchCache,
    VoxelTable,
    cached_answer,
    nearer_point,
    nearer_surfel,
    neighbour,
    nothing_found,
    pair_on,
    remember,
    source_rule,
    voxel_candidates,
    voxel_coord,
)

BLOCK_DIM = 32  # a block of one warp: a lane a voxel (27 of 32 busy), the merges within the warp
wp.set_module_options({"enable_backward": False, "block_dim": BLOCK_DIM})

UNFOUND = wp.constant(1 << 20)  # a lane's rank where it found nothing: UNFOUND + lane, after every voxel index
NO_RANK = wp.constant(1 << 30)  # above every rank


@wp.func
def lane_search(q: wp.vec3, voxel: wp.float64, table: VoxelTable, lane: int):
    """Lane ``lane``'s share of :func:`~.voxel_map.search` for ``q``: voxels ``lane, lane + block_dim, …`` merged in
    that order, with the rank of the voxel its nearest point and its nearest surfel came from (the voxel's index,
    ``UNFOUND + lane`` where it found none: ranks are unique in the block)."""
    c = voxel_coord(wp.vec3d(q), voxel)
    best_p, best_d2, second_d2, surfel, surfel_d2, surfel_second_d2 = nothing_found(q)
    point_rank = UNFOUND + lane
    surfel_rank = UNFOUND + lane
    for k in range(lane, NEIGHBOURS, wp.block_dim()):
        p, d2, next_d2, s, sd2 = voxel_candidates(q, neighbour(c, k), table)
        if d2 < best_d2:
            point_rank = k
        best_p, best_d2, second_d2 = nearer_point(best_p, best_d2, second_d2, p, d2, next_d2)
        if sd2 < surfel_d2:
            surfel_rank = k
        surfel, surfel_d2, surfel_second_d2 = nearer_surfel(surfel, surfel_d2, surfel_second_d2, s, sd2)
    return best_p, best_d2, second_d2, point_rank, surfel, surfel_d2, surfel_second_d2, surfel_rank


@wp.func
def winner(d2: float, rank: int):
    """Over the block: the smallest ``d2`` and the smallest rank among the lanes that hold it (the first voxel met),
    and whether this lane is that one."""
    best = wp.tile_min(wp.tile(d2))[0]
    first = wp.tile_min(wp.tile(wp.where(d2 == best, rank, NO_RANK)))[0]
    return best, rank == first


@wp.func
def block_search(q: wp.vec3, voxel: wp.float64, table: VoxelTable, lane: int):
    """:func:`~.voxel_map.search` for ``q`` by the whole block (every lane must call it), the same answer in every
    lane: the nearest point, its squared distance and the next one's, the nearest surfel's slot, its squared
    distance and the next one's. The next distance is the smallest one besides the winner's, its lane's next or
    another lane's nearest."""
    p, d2, next_d2, point_rank, s, sd2, next_sd2, surfel_rank = lane_search(q, voxel, table, lane)
    best_d2, mine = winner(d2, point_rank)
    second_d2 = wp.tile_min(wp.tile(wp.where(mine, next_d2, d2)))[0]
    best_p = wp.tile_sum(wp.tile(wp.where(mine, p, wp.vec3()), preserve_type=True))[0]
    best_sd2, mine_s = winner(sd2, surfel_rank)
    second_sd2 = wp.tile_min(wp.tile(wp.where(mine_s, next_sd2, sd2)))[0]
    surfel = wp.tile_max(wp.tile(wp.where(mine_s, s, -1)))[0]
    return best_p, best_d2, second_d2, surfel, best_sd2, second_sd2


@wp.kernel
def split_system(source: ScanSource, voxel: wp.float64, table: VoxelTable, cache: SearchCache,
                 run: GaussNewtonRun):
    """:func:`~.voxel_map.icp_system` a block a source point (a tiled launch over the source's capacity): the
    point's search split over the block (:func:`block_search`), skipped where its cached answer stands (a
    non-empty ``cache``), then lane 0 pairs it by the source's rule and adds it into ``run.system``."""
    i, lane = wp.tid()
    if i >= source.count[0] or not running(run):  # the same in every lane: the block returns whole
        return
    x = wp.transform_point(run.transform[0], wp.vec3d(source.points[i]))
    q = wp.vec3(x)
    cached = cache.key.shape[0] > 0
    stands = False
    p = q
    d2 = float(wp.inf)
    s = int(-1)
    sd2 = float(wp.inf)
    if cached:
        stands, p, d2, s, sd2 = cached_answer(q, voxel, table, cache, i)
    if not stands:  # the same in every lane
        p, d2, second_d2, s, sd2, second_sd2 = block_search(q, voxel, table, lane)
        if cached and lane == 0:
            remember(cache, i, q, voxel, p, d2, second_d2, s, second_sd2)
    if lane == 0:
        rule = source_rule(source)
        paired, target, n = pair_on(x, p, d2, s, sd2, table, rule)
        if paired:
            H, g, chi2, _ = no_pairs()
            H, g, chi2 = add_pair(H, g, chi2, x, target, n, rule.kernel)
            flush(H, g, chi2, 1, run.system, i)
