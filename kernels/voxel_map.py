"""A voxel hash map for LiDAR odometry: open addressing on int64 voxel keys, fixed point slots per voxel.

Points are float32 coordinates in the map's local frame (``structures/voxel_map.py`` keeps its origin near the
sensor). Voxel ``floor(p / v)`` is packed 21 bits per axis (relative to ``ORIGIN``, so ±2^20 voxels around the
local origin) into an int64 key, hashed and probed linearly; a voxel outside that range has no key
(:func:`in_key_range`): such points are never stored nor matched, so keys never alias. Keys are claimed with
``atomic_cas``; a removed voxel leaves a tombstone that lookups probe past and that inserts never reuse (so a key
is never stored twice); the host rehashes into a fresh table when claimed slots pass its load limit (and, moved
by a whole number of voxels, when the map's origin moves). A voxel holds up to ``N_max`` points, or, once it holds
enough points and they are planar, one surfel (a point and its unit normal) and no points.
"""

import warp as wp

from .gauss_newton import GaussNewtonRun, running
from .linalg import smallest_eigenvector
from .normal_equations import add_pair, flush, no_pairs
from .voxel_hash import (
    EMPTY,
    ORIGIN,
    TOMBSTONE,
    find,
    find_or_claim,
    in_key_range,
    local_key,
    pack_key,
    unpack_key,
    voxel_coord,
)
from .voxel_hash import KEY_RANGE as KEY_RANGE  # the host's range checks read it here

wp.set_module_options({"enable_backward": False})

SURFEL = wp.constant(1)  # flag: the voxel holds a surfel
FITTED = wp.constant(2)  # flag: the voxel was tested for a plane


@wp.struct
class VoxelTable:
    """The map's storage, one row per hash slot: the voxel key (``EMPTY`` / ``TOMBSTONE`` when free), the
    number of points, the flags (``SURFEL``, ``FITTED``), the point slots ``[capacity, N_max]``, the surfel's
    point and unit normal; ``used[0]`` counts claimed slots (live and tombstones)."""

    keys: wp.array(dtype=wp.int64)
    counts: wp.array(dtype=wp.int32)
    flags: wp.array(dtype=wp.int32)
    slots: wp.array2d(dtype=wp.vec3)
    surfel_points: wp.array(dtype=wp.vec3)
    surfel_normals: wp.array(dtype=wp.vec3)
    used: wp.array(dtype=wp.int32)


@wp.struct
class InsertRule:
    """Which points :func:`insert_points` stores: with uncertainties a point needs ``u ≤ point_max_uncertainty``
    and, to open a new voxel, ``u ≤ voxel_max_uncertainty``; a stored point closer than ``sqrt(min_distance2)``
    refuses it; at most ``max_used`` slots are claimed."""

    point_max_uncertainty: float
    voxel_max_uncertainty: float
    min_distance2: float
    max_used: int


@wp.kernel
def insert_keys(
    points: wp.array(dtype=wp.vec3),
    count: wp.array(dtype=wp.int32),
    uncertainty: wp.array(dtype=wp.float32),
    transform: wp.array(dtype=wp.mat44d),
    voxel: wp.float64,
    rule: InsertRule,
    moved: wp.array(dtype=wp.vec3),
    keys: wp.array(dtype=wp.int64),
):
    """Each of the first ``count[0]`` points moved by ``transform[0]`` (``moved``) and its voxel key, ``EMPTY`` for a
    point that ``rule`` refuses outright (``u > point_max_uncertainty``; ``uncertainty`` per point, or an empty
    array: every point passes), that lies beyond the keys' range (the map's checks keep inserts within it) or that
    is past the count."""
    i = wp.tid()
    if i >= count[0]:
        keys[i] = EMPTY
        return
    p = wp.vec3(wp.transform_point(transform[0], wp.vec3d(points[i])))
    moved[i] = p
    key = local_key(p, voxel)
    if uncertainty.shape[0] > 0:
        if uncertainty[i] > rule.point_max_uncertainty:
            key = EMPTY
    keys[i] = key


@wp.kernel
def iota(rows: wp.array(dtype=wp.int64)):
    """``rows[i] = i``."""
    i = wp.tid()
    rows[i] = wp.int64(i)


@wp.func
def add_point(table: VoxelTable, slot: int, p: wp.vec3, min_distance2: float):
    """Store ``p`` in voxel ``slot`` unless the voxel is a surfel or full, or holds a point within the minimum
    distance. Only one thread touches a voxel during an insert (:func:`insert_runs`)."""
    if (table.flags[slot] & SURFEL) != 0:
        return
    n = table.counts[slot]
    if n >= table.slots.shape[1]:
        return
    for j in range(n):
        if wp.length_sq(table.slots[slot, j] - p) < min_distance2:
            return
    table.slots[slot, n] = p
    table.counts[slot] = n + 1


@wp.func
def insert_run(
    r: int,
    begin: int,
    end: int,
    keys: wp.array(dtype=wp.int64),
    order: wp.array(dtype=wp.int64),
    moved: wp.array(dtype=wp.vec3),
    uncertainty: wp.array(dtype=wp.float32),
    table: VoxelTable,
    rule: InsertRule,
    refused: wp.array(dtype=wp.int32),
) -> int:
    """The thread of sorted row ``r`` of :func:`insert_runs`, whose keys are rows ``[begin, end)``: when ``r``
    starts a run, insert the run's points; returns how many it refused."""
    key = keys[r]
    if key == EMPTY or (r > begin and keys[r - 1] == key):
        return 0
    slot = find(table.keys, key)
    refusing = bool(False)
    refusals = int(0)
    j = r
    while j < end and keys[j] == key:
        i = int(order[j])
        j += 1
        if slot < 0:
            if uncertainty.shape[0] > 0:
                if uncertainty[i] > rule.voxel_max_uncertainty:
                    continue
            if not refusing:
                slot = find_or_claim(table.keys, key, table.used, rule.max_used)
            if slot < 0:
                refusing = True
                refused[i] = 1
                refusals += 1
                continue
        add_point(table, slot, moved[i], rule.min_distance2)
    return refusals


@wp.kernel
def insert_runs(
    keys: wp.array(dtype=wp.int64),
    order: wp.array(dtype=wp.int64),
    moved: wp.array(dtype=wp.vec3),
    uncertainty: wp.array(dtype=wp.float32),
    table: VoxelTable,
    rule: InsertRule,
    refused: wp.array(dtype=wp.int32),
    refusals: wp.array(dtype=wp.int32),
):
    """Insert the points of each run of equal ``keys`` (sorted, stably: ``order[r]`` is the point at sorted row
    ``r``) into its voxel, one thread per run, in point order: the map's contents do not depend on the thread
    schedule and equal those of a sequential insert. A point may open the voxel when it has no uncertainty or
    ``u ≤ voxel_max_uncertainty``; when the table refuses the claim (``rule.max_used``), that point and every later
    one of the run that may open it set ``refused[i]`` and count in ``refusals[0]`` (they retry in a grown table)."""
    refusing = insert_run(wp.tid(), 0, keys.shape[0], keys, order, moved, uncertainty, table, rule, refused)
    if refusing > 0:
        wp.atomic_add(refusals, 0, refusing)


@wp.func
def fit_surfel(table: VoxelTable, s: int, min_points: int, tolerance: wp.float64, min_spread2: wp.float64):
    """Slot ``s`` of :func:`fit_surfels`."""
    slots = table.slots
    n = wp.min(table.counts[s], slots.shape[1])
    if table.keys[s] < wp.int64(0) or n < min_points or (table.flags[s] & FITTED) != 0:
        return
    table.flags[s] = table.flags[s] | FITTED
    c = wp.vec3d()
    for j in range(n):
        c += wp.vec3d(slots[s, j])
    c = c / wp.float64(n)
    cov = wp.mat33d()
    for j in range(n):
        d = wp.vec3d(slots[s, j]) - c
        cov += wp.outer(d, d)
    normal, ev, k = smallest_eigenvector(cov)
    middle = ev[0] + ev[1] + ev[2] - ev[k] - wp.max(ev[0], wp.max(ev[1], ev[2]))
    if middle < min_spread2 * wp.float64(n):
        return
    normal = normal / wp.length(normal)
    nearest = int(0)
    best = wp.float64(1e300)
    for j in range(n):
        d = wp.vec3d(slots[s, j]) - c
        if wp.abs(wp.dot(normal, d)) > tolerance:
            return
        d2 = wp.dot(d, d)
        if d2 < best:
            best = d2
            nearest = j
    table.surfel_points[s] = slots[s, nearest]
    table.surfel_normals[s] = wp.vec3(normal)
    table.flags[s] = table.flags[s] | SURFEL
    table.counts[s] = 0


@wp.kernel
def fit_surfels(table: VoxelTable, min_points: int, tolerance: wp.float64, min_spread2: wp.float64):
    """Test each voxel once, when it first holds ``min_points`` points: if every point lies within ``tolerance``
    of the least-squares plane and the points spread over it (the middle eigenvalue of their covariance, scatter
    / n, ``>= min_spread2``, so the normal is well defined), the voxel becomes a surfel (its point nearest the
    centroid and the plane's unit normal) and drops its points."""
    fit_surfel(table, wp.tid(), min_points, tolerance, min_spread2)


@wp.func
def remove_if_far(table: VoxelTable, s: int, voxel: wp.float64, position: wp.vec3d, max_range: wp.float64):
    """Slot ``s`` of :func:`remove_far`."""
    key = table.keys[s]
    if key < wp.int64(0):
        return
    c = unpack_key(key)
    half = wp.float64(0.5)
    centre = wp.vec3d(
        (wp.float64(c[0]) + half) * voxel, (wp.float64(c[1]) + half) * voxel, (wp.float64(c[2]) + half) * voxel
    )
    if wp.length(centre - position) > max_range:
        table.keys[s] = TOMBSTONE
        table.counts[s] = 0
        table.flags[s] = 0


@wp.kernel
def remove_far(table: VoxelTable, voxel: wp.float64, position: wp.array(dtype=wp.vec3d), max_range: wp.float64):
    """Tombstone every voxel whose centre is farther than ``max_range`` from ``position[0]`` (a device value, so a
    captured launch replays with a new one)."""
    remove_if_far(table, wp.tid(), voxel, position[0], max_range)


@wp.kernel
def rehash(table: VoxelTable, target: VoxelTable, shift: wp.vec3l, voxel: wp.float64, lost: wp.array(dtype=wp.int32)):
    """Move every live voxel of ``table`` into the empty table ``target`` (tombstones are dropped), its voxel
    moved by ``−shift`` voxels and its points by ``−shift·voxel`` (a new local origin; zero: a plain rehash).
    Voxels that leave the keys' range are dropped; ``lost[0]`` counts those that found no slot (the host sizes
    ``target`` so that none do, and raises if any did)."""
    s = wp.tid()
    key = table.keys[s]
    if key < wp.int64(0):
        return
    c = unpack_key(key) - shift
    if not in_key_range(c):
        return
    t = find_or_claim(target.keys, pack_key(c, ORIGIN), target.used, target.keys.shape[0] - 1)
    if t < 0:
        wp.atomic_add(lost, 0, 1)
        return
    d = wp.vec3(wp.vec3d(wp.float64(shift[0]), wp.float64(shift[1]), wp.float64(shift[2])) * voxel)
    target.counts[t] = table.counts[s]
    target.flags[t] = table.flags[s]
    target.surfel_points[t] = table.surfel_points[s] - d
    target.surfel_normals[t] = table.surfel_normals[s]
    for j in range(wp.min(table.counts[s], table.slots.shape[1])):
        target.slots[t, j] = table.slots[s, j] - d


NEIGHBOURS = wp.constant(27)  # the voxels a search visits: the query's and the 26 around it


@wp.func
def neighbour(c: wp.vec3l, k: int) -> wp.vec3l:
    """Voxel ``k`` of the 27 around ``c``, x fastest: ``k = 9·(dz + 1) + 3·(dy + 1) + dx + 1``."""
    return c + wp.vec3l(wp.int64(k % 3 - 1), wp.int64((k // 3) % 3 - 1), wp.int64(k // 9 - 1))


@wp.func
def nearer_point(best_p: wp.vec3, best_d2: float, second_d2: float, p: wp.vec3, d2: float, next_d2: float):
    """The nearest point and the two smallest squared distances of the candidates so far ``(best_p, best_d2,
    second_d2)`` and of a group whose nearest is ``p`` at ``d2`` and next nearest at ``next_d2``, the group met
    after them: on equal distances the first met wins."""
    if d2 < best_d2:
        return p, d2, wp.min(best_d2, next_d2)
    return best_p, best_d2, wp.min(second_d2, d2)


@wp.func
def nearer_surfel(best: int, best_d2: float, second_d2: float, s: int, d2: float):
    """:func:`nearer_point` for surfel slots, a group of one surfel ``s`` at ``d2``."""
    if d2 < best_d2:
        return s, d2, best_d2
    return best, best_d2, wp.min(second_d2, d2)


@wp.func
def voxel_candidates(q: wp.vec3, cell: wp.vec3l, table: VoxelTable):
    """Voxel ``cell``'s part of :func:`search` for ``q``: its nearest point, that squared distance and the next
    point's, its surfel's slot and squared distance (``inf`` / -1 where none; a voxel holds points or a surfel)."""
    p = q
    d2 = float(wp.inf)
    next_d2 = float(wp.inf)
    surfel = int(-1)
    surfel_d2 = float(wp.inf)
    s = int(-1)
    if in_key_range(cell):
        s = find(table.keys, pack_key(cell, ORIGIN))
    if s >= 0:
        if (table.flags[s] & SURFEL) != 0:
            surfel = s
            surfel_d2 = wp.length_sq(table.surfel_points[s] - q)
        else:
            for j in range(table.counts[s]):
                point = table.slots[s, j]
                p, d2, next_d2 = nearer_point(p, d2, next_d2, point, wp.length_sq(point - q), float(wp.inf))
    return p, d2, next_d2, surfel, surfel_d2


@wp.func
def nothing_found(q: wp.vec3):
    """Where a search's merge starts: no point (``q`` at ``inf``, the next at ``inf``), no surfel (-1, ``inf``,
    ``inf``)."""
    return q, float(wp.inf), float(wp.inf), int(-1), float(wp.inf), float(wp.inf)


@wp.func
def search(q: wp.vec3, voxel: wp.float64, table: VoxelTable):
    """Among the 27 voxels around ``q`` (in :func:`neighbour`'s order): the nearest point and its squared distance,
    the squared distance of the next nearest point, the slot of the surfel whose point is nearest, that squared
    distance and the next surfel's (``inf`` / -1 when there is none). On equal distances the first met wins."""
    c = voxel_coord(wp.vec3d(q), voxel)
    best_p, best_d2, second_d2, surfel, surfel_d2, surfel_second_d2 = nothing_found(q)
    for k in range(NEIGHBOURS):
        p, d2, next_d2, s, sd2 = voxel_candidates(q, neighbour(c, k), table)
        best_p, best_d2, second_d2 = nearer_point(best_p, best_d2, second_d2, p, d2, next_d2)
        surfel, surfel_d2, surfel_second_d2 = nearer_surfel(surfel, surfel_d2, surfel_second_d2, s, sd2)
    return best_p, best_d2, second_d2, surfel, surfel_d2, surfel_second_d2


@wp.struct
class SearchCache:
    """Per source point, the last :func:`search` between Gauss-Newton iterations of one frame (the map is fixed
    meanwhile): the voxel key searched around (EMPTY: none yet), where, the nearest point, the surfel slot (-1:
    none), and the distances below which no other point / surfel of that neighbourhood can be (``inf``: it is
    the only one; a negative point bound: there is no point)."""

    key: wp.array(dtype=wp.int64)
    anchor: wp.array(dtype=wp.vec3)
    point: wp.array(dtype=wp.vec3)
    point_bound: wp.array(dtype=float)
    surfel: wp.array(dtype=wp.int32)
    surfel_bound: wp.array(dtype=float)


@wp.func
def cached_answer(q: wp.vec3, voxel: wp.float64, table: VoxelTable, cache: SearchCache, i: int):
    """Source point ``i``'s cached answer at ``q`` (nearest point, its squared distance, surfel slot, its squared
    distance) and whether it stands: ``q`` is in the voxel last searched around (so the 27 voxels are the same) and
    the cached nearest point and surfel are each nearer than their bound minus ``‖q − anchor‖``, which no other
    candidate can undercut (triangle inequality), so a search would give the same answer."""
    p = q
    d2 = float(wp.inf)
    s = int(-1)
    sd2 = float(wp.inf)
    key = local_key(q, voxel)
    if key == EMPTY or cache.key[i] != key:
        return False, p, d2, s, sd2
    drift = wp.length(q - cache.anchor[i])
    bound = cache.point_bound[i]  # < 0: the neighbourhood has no point, and still has none
    if bound >= 0.0:
        p = cache.point[i]
        d2 = wp.length_sq(p - q)
    s = cache.surfel[i]
    if s >= 0:
        sd2 = wp.length_sq(table.surfel_points[s] - q)
    stands = (bound < 0.0 or wp.sqrt(d2) < bound - drift) and (s < 0 or wp.sqrt(sd2) < cache.surfel_bound[i] - drift)
    return stands, p, d2, s, sd2


@wp.func
def remember(cache: SearchCache, i: int, q: wp.vec3, voxel: wp.float64, p: wp.vec3, d2: float, second_d2: float,
             s: int, surfel_second_d2: float):
    """Keep a search's answer for source point ``i`` at ``q`` in ``cache``, with the bounds :func:`cached_answer`
    tests."""
    cache.key[i] = local_key(q, voxel)
    cache.anchor[i] = q
    cache.point[i] = p
    cache.point_bound[i] = wp.where(d2 < wp.inf, wp.sqrt(second_d2), -1.0)
    cache.surfel[i] = s
    cache.surfel_bound[i] = wp.sqrt(surfel_second_d2)


@wp.func
def cached_search(q: wp.vec3, voxel: wp.float64, table: VoxelTable, cache: SearchCache, i: int):
    """:func:`search` for source point ``i`` (nearest point, its squared distance, surfel slot, its squared
    distance), skipped when :func:`cached_answer` stands: the answer is the same."""
    stands, p, d2, s, sd2 = cached_answer(q, voxel, table, cache, i)
    if stands:
        return p, d2, s, sd2
    p, d2, second_d2, s, sd2, surfel_second_d2 = search(q, voxel, table)
    remember(cache, i, q, voxel, p, d2, second_d2, s, surfel_second_d2)
    return p, d2, s, sd2


@wp.kernel
def nearest(
    queries: wp.array(dtype=wp.vec3),
    voxel: wp.float64,
    table: VoxelTable,
    out_points: wp.array(dtype=wp.vec3),
    out_d2: wp.array(dtype=float),
    out_surfel_points: wp.array(dtype=wp.vec3),
    out_surfel_normals: wp.array(dtype=wp.vec3),
    out_surfel_d2: wp.array(dtype=float),
):
    """Per query, :func:`search`'s nearest point and nearest surfel (zero vectors where none)."""
    i = wp.tid()
    q = queries[i]
    p, d2, _, s, sd2, _ = search(q, voxel, table)
    out_points[i] = wp.where(d2 < wp.inf, p, wp.vec3())
    out_d2[i] = d2
    out_surfel_d2[i] = sd2
    if s >= 0:
        out_surfel_points[i] = table.surfel_points[s]
        out_surfel_normals[i] = table.surfel_normals[s]
    else:
        out_surfel_points[i] = wp.vec3()
        out_surfel_normals[i] = wp.vec3()


@wp.struct
class PairRule:
    """Which scan-to-map pairs :func:`map_pair` makes and how they are weighed: a plane pair on the nearest surfel
    whose point is within ``sqrt(surfel_range2)`` and no farther than the nearest map point, when ``|n·(x − s)| ≤
    max_distance``; else the nearest point within ``max_distance`` (metres); Geman-McClure scale ``kernel``
    (m², :mod:`.normal_equations`)."""

    max_distance: wp.float64
    surfel_range2: float
    kernel: wp.float64


@wp.func
def pair_on(x: wp.vec3d, p: wp.vec3, d2: float, k: int, sd2: float, table: VoxelTable, rule: PairRule):
    """A source point at ``x`` paired by ``rule`` from its search's answer (nearest point ``p`` at ``d2``, surfel
    slot ``k`` at ``sd2``): ``(paired, q, n)``, the target point and the plane normal (zero for a point pair)."""
    q = wp.vec3d(p)
    n = wp.vec3d()
    paired = wp.float64(d2) <= rule.max_distance * rule.max_distance
    if k >= 0 and sd2 <= rule.surfel_range2 and sd2 <= d2:
        s = wp.vec3d(table.surfel_points[k])
        normal = wp.vec3d(table.surfel_normals[k])
        if wp.abs(wp.dot(normal, x - s)) <= rule.max_distance:  # the plane pair takes precedence
            q = s
            n = normal
            paired = True
    return paired, q, n


@wp.func
def map_pair(x: wp.vec3d, voxel: wp.float64, table: VoxelTable, cache: SearchCache, i: int, rule: PairRule):
    """Source point ``i`` at ``x`` paired by ``rule`` (:func:`pair_on`), its search through ``cache`` when it is not
    empty (:func:`cached_search`)."""
    q32 = wp.vec3(x)
    if cache.key.shape[0] > 0:
        p, d2, k, sd2 = cached_search(q32, voxel, table, cache, i)
    else:
        p, d2, _, k, sd2, _ = search(q32, voxel, table)
    return pair_on(x, p, d2, k, sd2, table, rule)


@wp.func
def map_sums(source: wp.array(dtype=wp.vec3), first: int, end: int, stride: int, T: wp.mat44d, voxel: wp.float64,
             table: VoxelTable, cache: SearchCache, rule: PairRule):
    """The partial system ``(H, g, χ², pairs)`` of source points ``first, first + stride, …`` below ``end`` at
    ``x = T·p``, each paired by :func:`map_pair`."""
    H, g, chi2, pairs = no_pairs()
    i = first
    while i < end:
        x = wp.transform_point(T, wp.vec3d(source[i]))
        paired, q, n = map_pair(x, voxel, table, cache, i, rule)
        if paired:
            H, g, chi2 = add_pair(H, g, chi2, x, q, n, rule.kernel)
            pairs += 1
        i += stride
    return H, g, chi2, pairs


@wp.struct
class ScanSource:
    """What :func:`icp_system` reads when it runs, so a captured launch replays on new contents: the source points
    (``points[:count[0]]``, sensor frame) and the :class:`PairRule` as ``rule = [max_distance, surfel_range²,
    kernel]``."""

    points: wp.array(dtype=wp.vec3)
    count: wp.array(dtype=wp.int32)
    rule: wp.array(dtype=wp.float64)


@wp.kernel
def load_source(rows: wp.array(dtype=wp.vec3), count: wp.array(dtype=wp.int32), source: ScanSource,
                cache: SearchCache):
    """A source loaded on the device: thread ``i`` copies ``rows[i]`` for ``i < count[0]`` (at most the source's
    capacity, the count it keeps) and clears its search cache entry (no search yet)."""
    i = wp.tid()
    n = wp.min(count[0], source.points.shape[0])
    if i == 0:
        source.count[0] = n
    if i < n:
        source.points[i] = rows[i]
    if i < cache.key.shape[0]:
        cache.key[i] = EMPTY


@wp.func
def source_rule(source: ScanSource) -> PairRule:
    """The :class:`PairRule` that ``source.rule`` holds."""
    rule = PairRule()
    rule.max_distance = source.rule[0]
    rule.surfel_range2 = float(source.rule[1])
    rule.kernel = source.rule[2]
    return rule


@wp.kernel
def icp_system(
    source: ScanSource,
    voxel: wp.float64,
    table: VoxelTable,
    cache: SearchCache,
    stride: int,
    run: GaussNewtonRun,
):
    """Scan-to-map normal equations into ``run.system``: each source point ``x = T·p`` pairs by the source's rule
    (:class:`ScanSource`, :func:`map_pair`); thread ``t`` takes points ``t, t + stride, …``. With a non-empty
    ``cache`` (an entry per source point) the searches go through :func:`cached_search`. ``T = run.transform[0]``;
    nothing is done once the run has stopped (``kernels.gauss_newton``)."""
    if not running(run):
        return
    H, g, chi2, pairs = map_sums(source.points, wp.tid(), source.count[0], stride, run.transform[0], voxel, table,
                                 cache, source_rule(source))
    flush(H, g, chi2, pairs, run.system, wp.tid())
