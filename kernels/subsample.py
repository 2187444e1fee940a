"""Voxel-grid subsampling: an open-addressing hash table from voxel key to its first (lowest) point.

The op (``ops/subsample.py``) computes each point's voxel ``floor(p / v)`` in float64 on the world coordinates and
passes it relative to the cloud's lowest voxel, with the point relative to that voxel's corner (float64), so
nothing depends on the distance to the world origin; voxels are packed 21 bits per axis into an int64 key (the op
refuses extents that would alias). Output voxels are ordered by their first point, which makes
the result deterministic whatever the thread schedule.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

EMPTY = wp.constant(wp.int64(-1))
BITS = 21
MASK = wp.constant(wp.int64((1 << BITS) - 1))


@wp.func
def voxel_coord(p: wp.vec3d, voxel: wp.float64) -> wp.vec3l:
    return wp.vec3l(
        wp.int64(wp.floor(p[0] / voxel)), wp.int64(wp.floor(p[1] / voxel)), wp.int64(wp.floor(p[2] / voxel))
    )


@wp.kernel
def local_cells(
    points: wp.array(dtype=wp.vec3d),
    offset: int,
    lowest: wp.vec3l,
    voxel: wp.float64,
    cells: wp.array(dtype=wp.vec3l),
    local: wp.array(dtype=wp.vec3d),
):
    """Point ``offset + i``'s voxel ``floor(p / v)`` (world coordinates, float64) minus the cloud's ``lowest`` voxel,
    and, where ``local`` is non-empty, the point relative to that voxel's corner."""
    i = offset + wp.tid()
    p = points[i]
    cells[i] = voxel_coord(p, voxel) - lowest
    if local.shape[0] > 0:
        local[i] = p - wp.vec3d(wp.float64(lowest[0]), wp.float64(lowest[1]), wp.float64(lowest[2])) * voxel


@wp.func
def pack_key(c: wp.vec3l, origin: wp.vec3l) -> wp.int64:
    d = c - origin
    return (d[0] & MASK) | ((d[1] & MASK) << wp.int64(21)) | ((d[2] & MASK) << wp.int64(42))


@wp.func
def slot_of(key: wp.int64, capacity_mask: wp.int64) -> wp.int64:
    h = wp.uint64(key) * wp.uint64(0x9E3779B97F4A7C15)
    return wp.int64(h >> wp.uint64(29)) & capacity_mask


@wp.func
def claim_slot(keys: wp.array(dtype=wp.int64), key: wp.int64) -> int:
    """The slot of ``key``, claimed when absent (linear probing; the caller sizes the table so it never fills)."""
    mask = wp.int64(keys.shape[0] - 1)
    slot = slot_of(key, mask)
    while True:
        prev = wp.atomic_cas(keys, int(slot), EMPTY, key)
        if prev == EMPTY or prev == key:
            break
        slot = (slot + wp.int64(1)) & mask
    return int(slot)


@wp.kernel
def insert_voxels(
    cells: wp.array(dtype=wp.vec3l),
    offset: int,
    table_keys: wp.array(dtype=wp.int64),
    table_first: wp.array(dtype=wp.int32),
    point_slot: wp.array(dtype=wp.int32),
):
    """Find or claim each point's voxel slot (linear probing; ``cells`` relative to the cloud's lowest voxel) and
    keep the lowest point index there."""
    i = wp.tid()
    slot = claim_slot(table_keys, pack_key(cells[offset + i], wp.vec3l()))
    point_slot[i] = slot
    wp.atomic_min(table_first, slot, i)


@wp.kernel
def mark_first(
    table_first: wp.array(dtype=wp.int32),
    point_slot: wp.array(dtype=wp.int32),
    is_first: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    is_first[i] = wp.where(table_first[point_slot[i]] == i, 1, 0)


@wp.kernel
def assign_rows(
    table_first: wp.array(dtype=wp.int32),
    point_slot: wp.array(dtype=wp.int32),
    first_rank: wp.array(dtype=wp.int32),
    out_offset: int,
    inverse: wp.array(dtype=wp.int64),
    in_offset: int,
):
    """``inverse[i]``: the output row of point i's voxel, the rank of the voxel's first point."""
    i = wp.tid()
    inverse[in_offset + i] = wp.int64(out_offset + first_rank[table_first[point_slot[i]]])


@wp.kernel
def accumulate_offsets(
    points: wp.array(dtype=wp.vec3d),
    inverse: wp.array(dtype=wp.int64),
    anchor: wp.array(dtype=wp.vec3d),
    sums: wp.array(dtype=wp.vec3),
    counts: wp.array(dtype=wp.float32),
):
    """Sum ``p - anchor`` per voxel in float32 (the anchor is the voxel's first point: the offsets are within a
    voxel, so the float32 sums stay small and precise)."""
    i = wp.tid()
    row = int(inverse[i])
    wp.atomic_add(sums, row, wp.vec3(points[i] - anchor[row]))
    wp.atomic_add(counts, row, 1.0)


@wp.kernel
def finish_barycenter(
    anchor: wp.array(dtype=wp.vec3d),
    sums: wp.array(dtype=wp.vec3),
    counts: wp.array(dtype=wp.float32),
    out: wp.array(dtype=wp.vec3d),
):
    r = wp.tid()
    out[r] = anchor[r] + wp.vec3d(sums[r] / counts[r])


@wp.func
def center_d2(p: wp.vec3d, c: wp.vec3l, voxel: wp.float64) -> float:
    """Squared distance of ``p`` to the centre of voxel ``c`` (same frame)."""
    half = wp.float64(0.5)
    d = p - wp.vec3d(wp.float64(c[0]) + half, wp.float64(c[1]) + half, wp.float64(c[2]) + half) * voxel
    return float(wp.dot(d, d))


@wp.kernel
def nearest_center_distance(
    points: wp.array(dtype=wp.vec3d),
    cells: wp.array(dtype=wp.vec3l),
    inverse: wp.array(dtype=wp.int64),
    voxel: wp.float64,
    best_d2: wp.array(dtype=float),
):
    i = wp.tid()
    wp.atomic_min(best_d2, int(inverse[i]), center_d2(points[i], cells[i], voxel))


@wp.kernel
def nearest_center_index(
    points: wp.array(dtype=wp.vec3d),
    cells: wp.array(dtype=wp.vec3l),
    inverse: wp.array(dtype=wp.int64),
    voxel: wp.float64,
    best_d2: wp.array(dtype=float),
    best_idx: wp.array(dtype=wp.int32),
):
    """Among the points at the minimal centre distance, keep the lowest index."""
    i = wp.tid()
    row = int(inverse[i])
    if center_d2(points[i], cells[i], voxel) == best_d2[row]:
        wp.atomic_min(best_idx, row, i)
