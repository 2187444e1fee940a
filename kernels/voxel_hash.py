"""Voxel keys and the open-addressing hash tables built on them (subsampling, the sweep pass, the voxel map).

A voxel is ``floor(p / v)`` computed in float64. Its key packs its offset from an origin voxel 21 bits per axis
into an int64 (:func:`pack_key`; one-to-one while each offset lies in ``[0, 2²¹)``, which callers guarantee or
test with :func:`in_key_range`). Around the local origin the keys span ``ORIGIN + [0, KEY_RANGE)`` per axis:
±2²⁰ voxels. Tables are power-of-two int64 arrays probed linearly from a Fibonacci hash of the key; a free slot
holds ``EMPTY``, a removed one ``TOMBSTONE`` (only the voxel map removes: lookups probe past tombstones and claims
never reuse them, so a key is never stored twice). Keys are claimed with ``atomic_cas``.

A first-point table (:class:`FirstPoints`) keeps, per voxel, the lowest index of the points hashed into it:
the result does not depend on the thread schedule.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

BITS = 21
KEY_RANGE = 1 << BITS  # voxels per axis that have a key around an origin voxel
EMPTY = wp.constant(wp.int64(-1))
TOMBSTONE = wp.constant(wp.int64(-2))
MASK = wp.constant(wp.int64(KEY_RANGE - 1))
ORIGIN = wp.constant(wp.vec3l(-(KEY_RANGE // 2), -(KEY_RANGE // 2), -(KEY_RANGE // 2)))
NO_SLOT = wp.constant(-1)


@wp.func
def voxel_coord(p: wp.vec3d, voxel: wp.float64) -> wp.vec3l:
    """The voxel ``floor(p / v)`` of ``p``."""
    return wp.vec3l(
        wp.int64(wp.floor(p[0] / voxel)), wp.int64(wp.floor(p[1] / voxel)), wp.int64(wp.floor(p[2] / voxel))
    )


@wp.func
def pack_key(c: wp.vec3l, origin: wp.vec3l) -> wp.int64:
    """The key of voxel ``c``: its offset from ``origin``, 21 bits per axis."""
    d = c - origin
    return (d[0] & MASK) | ((d[1] & MASK) << wp.int64(21)) | ((d[2] & MASK) << wp.int64(42))


@wp.func
def unpack_key(key: wp.int64) -> wp.vec3l:
    """The voxel of a key packed around ``ORIGIN``."""
    return wp.vec3l(key & MASK, (key >> wp.int64(21)) & MASK, (key >> wp.int64(42)) & MASK) + ORIGIN


@wp.func
def in_key_range(c: wp.vec3l) -> bool:
    """Whether voxel ``c`` has a key around ``ORIGIN`` (``pack_key(c, ORIGIN)`` is one-to-one on this range)."""
    d = c - ORIGIN
    zero = wp.int64(0)
    return (d[0] >= zero and d[1] >= zero and d[2] >= zero and d[0] <= MASK and d[1] <= MASK
            and d[2] <= MASK)


@wp.func
def local_key(p: wp.vec3, voxel: wp.float64) -> wp.int64:
    """The key of ``p``'s voxel around ``ORIGIN``, ``EMPTY`` where it has none."""
    c = voxel_coord(wp.vec3d(p), voxel)
    key = EMPTY
    if in_key_range(c):
        key = pack_key(c, ORIGIN)
    return key


@wp.func
def home_slot(key: wp.int64, capacity_mask: wp.int64) -> wp.int64:
    """Where probing for ``key`` starts (Fibonacci hashing)."""
    h = wp.uint64(key) * wp.uint64(0x9E3779B97F4A7C15)
    return wp.int64(h >> wp.uint64(29)) & capacity_mask


@wp.func
def probe(keys: wp.array(dtype=wp.int64), key: wp.int64, may_claim: bool):
    """``(slot, claimed)``: the slot holding ``key`` (probing past other keys and tombstones) or, when absent and
    ``may_claim``, the first ``EMPTY`` slot claimed for it (``claimed``: by this call); ``(-1, False)`` when absent
    and not claimed. At most one pass over the table: a full table ends the probe with -1 instead of spinning."""
    mask = wp.int64(keys.shape[0] - 1)
    slot = home_slot(key, mask)
    found = int(NO_SLOT)
    claimed = bool(False)
    for _ in range(keys.shape[0]):
        k = keys[int(slot)]
        if k == key:
            found = int(slot)
            break
        if k == EMPTY:
            if not may_claim:
                break
            prev = wp.atomic_cas(keys, int(slot), EMPTY, key)
            if prev == EMPTY or prev == key:
                found = int(slot)
                claimed = prev == EMPTY
                break
        slot = (slot + wp.int64(1)) & mask
    return found, claimed


@wp.func
def find(keys: wp.array(dtype=wp.int64), key: wp.int64) -> int:
    """The slot holding ``key``, or -1."""
    slot, claimed = probe(keys, key, False)
    return slot


@wp.func
def claim(keys: wp.array(dtype=wp.int64), key: wp.int64) -> int:
    """The slot of ``key``, claimed when absent; -1 only if the table is full (callers size it over twice the
    keys, so it never is)."""
    slot, claimed = probe(keys, key, True)
    return slot


@wp.func
def find_or_claim(keys: wp.array(dtype=wp.int64), key: wp.int64, used: wp.array(dtype=wp.int32), max_used: int) -> int:
    """The slot of ``key``, claiming an empty one when absent, or -1 when absent and the budget is spent.

    ``used[0]`` counts the claimed slots. A claim first reserves one unit of the budget with an atomic add and
    gives it back if another thread took the slot (or the key) first, so however many threads race, at most
    ``max_used`` slots are ever claimed: with ``max_used`` below the capacity an ``EMPTY`` slot always remains and
    every probe ends. (Testing ``used[0]`` before probing instead would let racing threads all pass, fill the table
    and spin.)"""
    slot, claimed = probe(keys, key, False)
    if slot >= 0:
        return slot
    if wp.atomic_add(used, 0, 1) >= max_used:
        wp.atomic_sub(used, 0, 1)
        return int(NO_SLOT)
    slot, claimed = probe(keys, key, True)
    if not claimed:  # another thread claimed this key meanwhile (or, never here, the table was full)
        wp.atomic_sub(used, 0, 1)
    return slot


@wp.struct
class FirstPoints:
    """A first-point voxel table: ``keys`` (``EMPTY`` when free; a power of two over twice the points),
    ``first`` the lowest point index hashed into each slot (int32 max when none) and ``slot`` each point's slot
    (-1: not hashed)."""

    keys: wp.array(dtype=wp.int64)
    first: wp.array(dtype=wp.int32)
    slot: wp.array(dtype=wp.int32)


@wp.func
def keep_first(table: FirstPoints, i: int, key: wp.int64):
    """Hash point ``i`` into voxel ``key`` and keep the lowest index there."""
    s = claim(table.keys, key)
    table.slot[i] = s
    if s >= 0:
        wp.atomic_min(table.first, s, i)


@wp.func
def is_first(table: FirstPoints, i: int) -> bool:
    """Whether point ``i`` is the lowest index of its voxel (after every :func:`keep_first`)."""
    s = table.slot[i]
    return s >= 0 and table.first[s] == i
