"""Voxel-grid subsampling: a first-point hash table (``voxel_hash.FirstPoints``) from voxel key to its lowest point.

Each point's voxel ``floor(p / v)`` is computed in float64 on the world coordinates, relative to its cloud's lowest
voxel (from the cloud's lower bound, on the device), and the point is taken relative to that voxel's corner
(float64), so nothing depends on the distance to the world origin; the key packs that offset (the op refuses
extents that would alias). Output voxels are ordered by their first point, which makes the result deterministic
whatever the thread schedule. Point indices are global rows of the stacked batch; each cloud has its own table.
Each kernel also takes ``limit`` (int64): empty, every launched row is a point; one entry, rows from ``limit[0]`` on
are padding that the kernel skips (a buffer's capacity launched, its point count on the device: the padded TCKDD
pyramid, ``kdd_warp.models.padded``).
"""

from typing import Any, NamedTuple

import warp as wp

from .voxel_hash import FirstPoints, keep_first, pack_key, probe, voxel_coord

wp.set_module_options({"enable_backward": False})


@wp.struct
class Members:
    """Each point (float64, relative to its cloud's lowest voxel corner), its voxel (relative to the lowest voxel),
    its output row, and the voxel edge."""

    points: wp.array(dtype=wp.vec3d)
    cells: wp.array(dtype=wp.vec3l)
    inverse: wp.array(dtype=wp.int64)
    voxel: wp.float64


@wp.func
def beyond(limit: wp.array(dtype=wp.int64), i: int) -> bool:
    """Whether row ``i`` is padding (past the device count ``limit[0]``, when there is one)."""
    return limit.shape[0] > 0 and wp.int64(i) >= limit[0]


@wp.func
def corner_of(lowest: wp.vec3l, voxel: wp.float64) -> wp.vec3d:
    """The world corner of voxel ``lowest``."""
    return wp.vec3d(wp.float64(lowest[0]), wp.float64(lowest[1]), wp.float64(lowest[2])) * voxel


@wp.kernel
def insert_points(
    points: wp.array(dtype=Any),
    offset: int,
    lower: wp.array(dtype=Any),
    cloud: int,
    voxel: wp.float64,
    table: FirstPoints,
    cells: wp.array(dtype=wp.vec3l),
    local: wp.array(dtype=wp.vec3d),
    limit: wp.array(dtype=wp.int64),
):
    """Point ``offset + i`` of cloud ``cloud`` (lower bound ``lower[cloud]``): its voxel relative to the cloud's
    lowest voxel, where ``local`` is non-empty its coordinates relative to that voxel's corner, and its insertion
    into the cloud's first-point table (global point index)."""
    i = offset + wp.tid()
    if beyond(limit, i):
        return
    p = wp.vec3d(points[i])
    lowest = voxel_coord(wp.vec3d(lower[cloud]), voxel)
    c = voxel_coord(p, voxel) - lowest
    cells[i] = c
    if local.shape[0] > 0:
        local[i] = p - corner_of(lowest, voxel)
    keep_first(table, i, pack_key(c, wp.vec3l()))


@wp.kernel
def mark_first(table: FirstPoints, offset: int, flags: wp.array(dtype=wp.int32), first_of: wp.array(dtype=wp.int32),
               limit: wp.array(dtype=wp.int64)):
    """For point ``offset + i`` of the table's cloud: the first point of its voxel, and whether it is that point
    (padding rows: not, and their own)."""
    i = offset + wp.tid()
    if beyond(limit, i):
        first_of[i] = i
        flags[i] = 0
        return
    f = table.first[table.slot[i]]
    first_of[i] = f
    flags[i] = wp.where(f == i, 1, 0)


@wp.kernel
def assign_rows(
    first_of: wp.array(dtype=wp.int32),
    rank: wp.array(dtype=wp.int64),
    inverse: wp.array(dtype=wp.int64),
    first_points: wp.array(dtype=wp.int64),
    limit: wp.array(dtype=wp.int64),
):
    """``inverse[i]``: the output row of point i's voxel, ``rank[f] - 1`` (``rank`` the inclusive count of first
    points) for its first point ``f``; each voxel's first point lands at its row of ``first_points``."""
    i = wp.tid()
    if beyond(limit, i):
        return
    f = first_of[i]
    row = rank[f] - wp.int64(1)
    inverse[i] = row
    if f == i:
        first_points[row] = wp.int64(i)


@wp.kernel
def accumulate_offsets(
    members: Members, first_of: wp.array(dtype=wp.int32), sums: wp.array(dtype=wp.vec3),
    counts: wp.array(dtype=wp.float32), limit: wp.array(dtype=wp.int64)
):
    """Sum ``p - anchor`` per voxel in float32 (the anchor is the voxel's first point: the offsets are within a
    voxel, so the float32 sums stay small and precise)."""
    i = wp.tid()
    if beyond(limit, i):
        return
    row = int(members.inverse[i])
    wp.atomic_add(sums, row, wp.vec3(members.points[i] - members.points[first_of[i]]))
    wp.atomic_add(counts, row, 1.0)


@wp.kernel
def finish_barycenter(
    members: Members,
    offset: int,
    lower: wp.array(dtype=Any),
    cloud: int,
    first_of: wp.array(dtype=wp.int32),
    sums: wp.array(dtype=wp.vec3),
    counts: wp.array(dtype=wp.float32),
    out: wp.array(dtype=Any),
    limit: wp.array(dtype=wp.int64),
):
    """For each first point ``offset + i`` of cloud ``cloud``: its voxel's barycentre, in world coordinates and
    the output dtype (a voxel past ``out``'s rows, when the voxels outgrow a capacity, is not written)."""
    i = offset + wp.tid()
    if beyond(limit, i):
        return
    row = int(members.inverse[i])
    if first_of[i] == i and row < out.shape[0]:
        local = members.points[i] + wp.vec3d(sums[row] / counts[row])
        world = local + corner_of(voxel_coord(wp.vec3d(lower[cloud]), members.voxel), members.voxel)
        out[row] = type(out[row])(world)


@wp.func
def center_d2(p: wp.vec3d, c: wp.vec3l, voxel: wp.float64) -> float:
    """Squared distance of ``p`` to the centre of voxel ``c`` (same frame)."""
    half = wp.float64(0.5)
    d = p - wp.vec3d(wp.float64(c[0]) + half, wp.float64(c[1]) + half, wp.float64(c[2]) + half) * voxel
    return float(wp.dot(d, d))


@wp.kernel
def nearest_center_distance(members: Members, best_d2: wp.array(dtype=float)):
    i = wp.tid()
    wp.atomic_min(best_d2, int(members.inverse[i]), center_d2(members.points[i], members.cells[i], members.voxel))


@wp.kernel
def nearest_center_index(members: Members, best_d2: wp.array(dtype=float), best_idx: wp.array(dtype=wp.int32)):
    """Among the points at the minimal centre distance, keep the lowest index."""
    i = wp.tid()
    row = int(members.inverse[i])
    if center_d2(members.points[i], members.cells[i], members.voxel) == best_d2[row]:
        wp.atomic_min(best_idx, row, i)


@wp.kernel
def count_voxels(
    points: wp.array(dtype=Any), lower: wp.array(dtype=Any), voxels: wp.array(dtype=wp.float64),
    keys: wp.array2d(dtype=wp.int64), counts: wp.array(dtype=wp.int32)
):
    """Thread ``(k, i)``: point ``i``'s voxel at edge ``voxels[k]`` (relative to the cloud's lowest voxel there)
    claimed in table ``keys[k]``; the claim that takes a voxel's slot counts it into ``counts[k]``."""
    k, i = wp.tid()
    voxel = voxels[k]
    c = voxel_coord(wp.vec3d(points[i]), voxel) - voxel_coord(wp.vec3d(lower[0]), voxel)
    _, claimed = probe(keys[k], pack_key(c, wp.vec3l()), True)
    if claimed:
        wp.atomic_add(counts, k, 1)


class Overloads(NamedTuple):
    """The generic kernels for one point type, concrete: a launch of one skips the type inference."""

    insert_points: wp.Kernel
    finish_barycenter: wp.Kernel
    count_voxels: wp.Kernel


def _declare_overloads() -> dict:
    overloads = {}
    for vec in (wp.vec3f, wp.vec3d):
        points = wp.array(dtype=vec)
        overloads[vec] = Overloads(
            wp.overload(insert_points, {"points": points, "offset": int, "lower": points, "cloud": int,
                                        "voxel": wp.float64, "table": FirstPoints, "cells": wp.array(dtype=wp.vec3l),
                                        "local": wp.array(dtype=wp.vec3d), "limit": wp.array(dtype=wp.int64)}),
            wp.overload(finish_barycenter, {"members": Members, "offset": int, "lower": points, "cloud": int,
                                            "first_of": wp.array(dtype=wp.int32), "sums": wp.array(dtype=wp.vec3),
                                            "counts": wp.array(dtype=wp.float32), "out": points,
                                            "limit": wp.array(dtype=wp.int64)}),
            wp.overload(count_voxels, {"points": points, "lower": points, "voxels": wp.array(dtype=wp.float64),
                                       "keys": wp.array2d(dtype=wp.int64), "counts": wp.array(dtype=wp.int32)}))
    return overloads


OVERLOADS = _declare_overloads()  # by point type (wp.vec3f, wp.vec3d)
