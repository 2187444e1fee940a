"""Voxel-grid subsampling: an open-addressing hash table from voxel key to its first (lowest) point.

Voxel coordinates are ``floor(p / v)`` in float64, taken relative to the cloud's lowest voxel and
packed 21 bits per axis into an int64 key. Output voxels are ordered by their first point, which makes
the result deterministic whatever the thread schedule.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

EMPTY = wp.constant(wp.int64(-1))
BITS = 21
MASK = wp.constant(wp.int64((1 << BITS) - 1))


@wp.func
def voxel_coord(p: wp.vec3, voxel: wp.float64) -> wp.vec3l:
    return wp.vec3l(
        wp.int64(wp.floor(wp.float64(p[0]) / voxel)),
        wp.int64(wp.floor(wp.float64(p[1]) / voxel)),
        wp.int64(wp.floor(wp.float64(p[2]) / voxel)),
    )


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
    points: wp.array(dtype=wp.vec3),
    offset: int,
    voxel: wp.float64,
    origin: wp.vec3l,
    table_keys: wp.array(dtype=wp.int64),
    table_first: wp.array(dtype=wp.int32),
    point_slot: wp.array(dtype=wp.int32),
):
    """Find or claim each point's voxel slot (linear probing) and keep the lowest point index there."""
    i = wp.tid()
    slot = claim_slot(table_keys, pack_key(voxel_coord(points[offset + i], voxel), origin))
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
    points: wp.array(dtype=wp.vec3),
    inverse: wp.array(dtype=wp.int64),
    anchor: wp.array(dtype=wp.vec3),
    sums: wp.array(dtype=wp.vec3),
    counts: wp.array(dtype=wp.float32),
):
    """Sum ``p - anchor`` per voxel (the anchor is the voxel's first point, which keeps float32 sums
    small and precise at kilometre coordinates)."""
    i = wp.tid()
    row = int(inverse[i])
    wp.atomic_add(sums, row, points[i] - anchor[row])
    wp.atomic_add(counts, row, 1.0)


@wp.kernel
def finish_barycenter(
    anchor: wp.array(dtype=wp.vec3),
    sums: wp.array(dtype=wp.vec3),
    counts: wp.array(dtype=wp.float32),
    out: wp.array(dtype=wp.vec3),
):
    r = wp.tid()
    out[r] = anchor[r] + sums[r] / counts[r]


@wp.func
def center_d2(p: wp.vec3, voxel: wp.float64) -> float:
    c = voxel_coord(p, voxel)
    d = wp.vec3d(
        wp.float64(p[0]) - (wp.float64(c[0]) + wp.float64(0.5)) * voxel,
        wp.float64(p[1]) - (wp.float64(c[1]) + wp.float64(0.5)) * voxel,
        wp.float64(p[2]) - (wp.float64(c[2]) + wp.float64(0.5)) * voxel,
    )
    return float(wp.dot(d, d))


@wp.kernel
def nearest_center_distance(
    points: wp.array(dtype=wp.vec3),
    inverse: wp.array(dtype=wp.int64),
    voxel: wp.float64,
        best_d2: wp.array(dtype=float),
):
    i = wp.tid()
    wp.atomic_min(best_d2, int(inverse[i]), center_d2(points[i], voxel))


@wp.kernel
def nearest_center_index(
    points: wp.array(dtype=wp.vec3),
    inverse: wp.array(dtype=wp.int64),
    voxel: wp.float64,
        best_d2: wp.array(dtype=float),
    best_idx: wp.array(dtype=wp.int32),
):
    """Among the points at the minimal centre distance, keep the lowest index."""
    i = wp.tid()
    row = int(inverse[i])
    if center_d2(points[i], voxel) == best_d2[row]:
        wp.atomic_min(best_idx, row, i)
