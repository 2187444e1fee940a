"""Voxel-grid subsampling of stacked point clouds."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import warp as wp

from .. import _frame, _warp
from .._checks import check_lengths, check_points, check_positive, offsets
from .._limits import INT32_MAX
from ..kernels import subsample as K
from ..kernels import voxel_hash

MODES = ("barycenter", "first", "center_nearest")


class Subsampled(NamedTuple):
    """A grid subsample: ``points [S, 3]`` (one per voxel, in the input dtype), ``lengths [B]`` int64 (voxels per
    cloud) and ``inverse [N]`` int64 (the output row of each input point)."""

    points: torch.Tensor
    lengths: torch.Tensor
    inverse: torch.Tensor


def table_capacity(n: int) -> int:
    """Slots of a first-point table for ``n`` points: a power of two ``>= 2n`` (and ``>= 16``)."""
    return 1 << max(4, math.ceil(math.log2(max(2 * n, 1))))


def first_point_table(keys: torch.Tensor, first: torch.Tensor, slot: torch.Tensor) -> voxel_hash.FirstPoints:
    """The Warp view of a first-point table over torch buffers: ``keys`` int64 filled with ``EMPTY`` (-1), ``first``
    int32 filled with :data:`~kdd_warp._limits.INT32_MAX` (both ``[capacity]``), ``slot`` int32 ``[n]``."""
    table = voxel_hash.FirstPoints()
    table.keys, table.first, table.slot = _warp.to_warp(keys), _warp.to_warp(first), _warp.to_warp(slot)
    return table


def _members(local: torch.Tensor, cells: torch.Tensor, inverse: torch.Tensor, voxel_size: float) -> K.Members:
    members = K.Members()
    members.points, members.cells = _warp.to_warp(local, wp.vec3d), _warp.to_warp(cells, wp.vec3l)
    members.inverse, members.voxel = _warp.to_warp(inverse), wp.float64(voxel_size)
    return members


def _cloud_bounds(points: torch.Tensor, lengths: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Per cloud, the lower and upper bound of its points (``[B, 3]`` each, on the device; zero for empty clouds)."""
    if len(lengths) == 1:
        lo, hi = torch.aminmax(points, dim=0)
        return lo[None], hi[None]
    lo = torch.zeros((len(lengths), 3), dtype=points.dtype, device=points.device)
    hi = torch.zeros_like(lo)
    for b, (s0, s1) in enumerate(zip(offsets(lengths), offsets(lengths)[1:], strict=False)):
        if s1 > s0:
            torch.aminmax(points[s0:s1], dim=0, out=(lo[b], hi[b]))
    return lo, hi


def check_extent(values: list[float], voxel_size: float, clouds: int) -> None:
    """The host read of the cloud bounds (``[lo (B×3), hi (B×3)]``): finite, within the coordinate limit, and each
    cloud under ``2^BITS`` voxels along every axis."""
    if not all(map(math.isfinite, values)):
        raise ValueError("points contains NaN or inf")
    if max(map(abs, values), default=0.0) > _frame.COORDINATE_LIMIT:
        raise ValueError(f"points has coordinates beyond ±{_frame.COORDINATE_LIMIT:g} m")
    lo, hi = values[: 3 * clouds], values[3 * clouds:]
    span = (math.floor(h / voxel_size) - math.floor(v / voxel_size) for v, h in zip(lo, hi, strict=True))
    if max(span) >= 2**voxel_hash.BITS:
        raise ValueError(
            f"voxel_size {voxel_size} is too small for the cloud's extent: more than 2^{voxel_hash.BITS} "
            "voxels along one axis"
        )


def grid_subsample(
    points: torch.Tensor,
    voxel_size: float,
    lengths: torch.Tensor | None = None,
    mode: str = "barycenter",
) -> Subsampled:
    """Keep one point per voxel of a regular grid (voxel ``i`` spans ``[i·v, (i+1)·v)`` per axis).

    Args:
        points: ``[N, 3]`` float32/float64, on ``cpu`` or ``cuda``.
        voxel_size: voxel edge ``v`` (> 0).
        lengths: optional ``[B]`` int tensor splitting a stacked batch; voxels never mix clouds.
        mode: ``"barycenter"`` (mean of the voxel's points, KPConv), ``"first"`` (the lowest-index point
            of the voxel, KISS-ICP), or ``"center_nearest"`` (the point nearest the voxel centre, ties
            by lower index).

    Returns:
        :class:`Subsampled` ``(points [S, 3] in the input dtype, lengths [B] int64, inverse [N] int64)``: voxels in
        the order of their first point, cloud by cloud; ``inverse[i]`` is the output row of point ``i``.
        Voxels are ``floor(p / v)`` in float64 and the points are then taken relative to each cloud's lowest voxel
        corner (float64); barycentres are accumulated in float32 relative to each voxel's first point. So the
        answers do not depend on where the origin is; an extent over 2²¹ voxels along an axis raises
        ``ValueError`` (voxel keys would alias), as do coordinates beyond ±1e9 m.
    """
    check_points("points", points, finite=False)  # the core reads the bounds: it checks them there
    voxel_size = check_positive("voxel_size", voxel_size)
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    cloud_lengths = check_lengths("lengths", lengths, points.shape[0], points.device)
    return subsample(points, voxel_size, cloud_lengths, mode)


_NO_LIMIT: dict[str, wp.array] = {}  # by Warp device: the kernels' empty ``limit`` (every launched row a point)


def no_limit(device: str) -> wp.array:
    """The subsample kernels' empty ``limit`` on Warp ``device`` (made once)."""
    limit = _NO_LIMIT.get(device)
    if limit is None:
        limit = _NO_LIMIT[device] = wp.empty(0, dtype=wp.int64, device=device)
    return limit


def _first_points(points: torch.Tensor, lo: torch.Tensor, voxel_size: float, lengths: list[int], with_local: bool,
                  limit: wp.array | None = None):
    """Per point (global rows): its voxel relative to its cloud's lowest voxel (int64 ``[N, 3]``), with
    ``with_local`` its coordinates relative to that voxel's corner (float64 ``[N, 3]``, else empty), the first point
    of its voxel (int32 ``[N]``) and whether it is that point (int32 flags ``[N]``). One table per cloud; ``limit``:
    a one-cloud buffer's device count (rows past it are padding, see ``kernels/subsample.py``)."""
    n, device = points.shape[0], points.device
    starts = offsets(lengths)
    clouds = [(b, s0, s1) for b, (s0, s1) in enumerate(zip(starts, starts[1:], strict=False)) if s1 > s0]
    bases = offsets([table_capacity(s1 - s0) for _, s0, s1 in clouds])
    keys = torch.full((bases[-1],), -1, dtype=torch.int64, device=device)
    first = torch.full((bases[-1],), INT32_MAX, dtype=torch.int32, device=device)
    slot, first_of, flags = (torch.empty(n, dtype=torch.int32, device=device) for _ in range(3))
    cells = torch.empty((n, 3), dtype=torch.int64, device=device)
    local = torch.empty((n if with_local else 0, 3), dtype=torch.float64, device=device)
    vec = _warp.vec3_type(points.dtype)
    with _warp.scoped(points) as wdevice:
        limit = no_limit(wdevice) if limit is None else limit
        w_points, w_lo = _warp.to_arg(points, vec), _warp.to_arg(lo, vec)
        w_cells, w_local = _warp.to_arg(cells, wp.vec3l), _warp.to_arg(local, wp.vec3d)
        tables = [first_point_table(keys[b0:b1], first[b0:b1], slot) for b0, b1 in zip(bases, bases[1:], strict=False)]
        for (b, s0, s1), table in zip(clouds, tables, strict=True):
            wp.launch(K.OVERLOADS[vec].insert_points, s1 - s0, device=wdevice,
                      inputs=[w_points, s0, w_lo, b, wp.float64(voxel_size), table, w_cells, w_local, limit])
        w_first_of, w_flags = _warp.to_arg(first_of), _warp.to_arg(flags)
        for (_, s0, s1), table in zip(clouds, tables, strict=True):
            wp.launch(K.mark_first, s1 - s0, device=wdevice, inputs=[table, s0, w_flags, w_first_of, limit])
    return cells, local, first_of, flags


def _output_rows(first_of: torch.Tensor, flags: torch.Tensor, limit: wp.array | None = None):
    """``(rank [N + 1], inverse [N], first_points [N])``: ``rank[i]`` the first points among rows ``< i``, each
    point's output row and, at each output row, its voxel's first point (the first ``S`` entries are set)."""
    n = first_of.shape[0]
    rank = torch.zeros(n + 1, dtype=torch.int64, device=first_of.device)
    torch.cumsum(flags, 0, out=rank[1:])
    inverse, first_points = torch.empty(n, dtype=torch.int64, device=first_of.device), torch.empty_like(rank[1:])
    with _warp.scoped(first_of) as wdevice:
        wp.launch(K.assign_rows, n, device=wdevice, inputs=[_warp.to_arg(first_of), _warp.to_arg(rank[1:]),
                                                           _warp.to_arg(inverse), _warp.to_arg(first_points),
                                                           no_limit(wdevice) if limit is None else limit])
    return rank, inverse, first_points


def _read_sizes(rank: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, voxel_size: float,
                lengths: list[int]) -> tuple[torch.Tensor, int, list[int]]:
    """The call's one host read: the voxels per cloud (int64 ``[B]`` on the device, their total, and the same per
    cloud on the host), with the bounds checked (:func:`check_extent`)."""
    one = len(lengths) == 1  # one cloud: its total is rank's last entry, on the device already (no copies)
    ends = rank[-1:] if one else rank[_warp.to_device(offsets(lengths)[1:], torch.int64, rank.device)]
    summary = torch.cat([ends.double(), lo.flatten().double(), hi.flatten().double()]).tolist()
    check_extent(summary[len(lengths):], voxel_size, len(lengths))
    totals = [int(v) for v in summary[: len(lengths)]]
    voxels = [b - a for a, b in zip([0, *totals[:-1]], totals, strict=True)]
    return ends if one else _warp.to_device(voxels, torch.int64, rank.device), totals[-1], voxels


def voxel_counts(points: torch.Tensor, voxel_sizes: list[float]) -> list[int]:
    """Unchecked: the occupied voxels of one non-empty cloud at each of ``voxel_sizes`` (the ``"first"``
    subsample's sizes; one launch and one host read for all). The caller bounds the sizes so that keys do not
    alias (:func:`check_extent`'s rule) and the tables' memory (``voxel_sizes`` × twice the points × 8 bytes)."""
    points, device = points.contiguous(), points.device
    lo, _ = _cloud_bounds(points, [points.shape[0]])
    keys = torch.full((len(voxel_sizes), table_capacity(points.shape[0])), -1, dtype=torch.int64, device=device)
    counts = torch.zeros(len(voxel_sizes), dtype=torch.int32, device=device)
    sizes = _warp.to_device(voxel_sizes, torch.float64, device)
    vec = _warp.vec3_type(points.dtype)
    with _warp.scoped(points) as wdevice:
        wp.launch(K.OVERLOADS[vec].count_voxels, (len(voxel_sizes), points.shape[0]), device=wdevice,
                  inputs=[_warp.to_arg(points, vec), _warp.to_arg(lo, vec), _warp.to_arg(sizes),
                          _warp.to_arg(keys), _warp.to_arg(counts)])
    return counts.tolist()


def _first_subsample(points: torch.Tensor, voxel_size: float, lengths: list[int]):
    """The ``"first"`` subsample of non-empty contiguous ``points`` as rows: ``(rows [S], sub_lengths [B] on the
    device, inverse [N], voxels per cloud on the host)``, in one host read."""
    lo, hi = _cloud_bounds(points, lengths)
    _, _, first_of, flags = _first_points(points, lo, voxel_size, lengths, False)
    rank, inverse, first_points = _output_rows(first_of, flags)
    sub_lengths, s, voxels = _read_sizes(rank, lo, hi, voxel_size, lengths)
    return first_points[:s], sub_lengths, inverse, voxels


def first_rows(points: torch.Tensor, voxel_size: float, lengths: list[int]) -> tuple[torch.Tensor, list[int]]:
    """Unchecked: the row of every voxel's first point (int64 ``[S]``, in the ``"first"`` subsample's order, so
    ``points[rows]`` is that subsample) and the voxels per cloud on the host, in one host read."""
    if points.shape[0] == 0:
        return torch.empty(0, dtype=torch.int64, device=points.device), [0] * len(lengths)
    rows, _, _, voxels = _first_subsample(points.contiguous(), voxel_size, lengths)
    return rows, voxels


def subsample(points: torch.Tensor, voxel_size: float, lengths: list[int], mode: str) -> Subsampled:
    """Unchecked core of :func:`grid_subsample`; it checks the points finite and in range from the bounds it reads
    anyway (one host read in all, after every launch that does not need the output size)."""
    return subsample_counts(points, voxel_size, lengths, mode)[0]


def subsample_counts(points: torch.Tensor, voxel_size: float, lengths: list[int],
                     mode: str) -> tuple[Subsampled, list[int]]:
    """:func:`subsample`, and its voxels per cloud on the host (read with the rest: no second read)."""
    n, device = points.shape[0], points.device
    if n == 0:
        return Subsampled(points[:0], torch.zeros(len(lengths), dtype=torch.int64, device=device),
                          torch.empty(0, dtype=torch.int64, device=device)), [0] * len(lengths)
    points = points.contiguous()
    if mode == "first":
        rows, sub_lengths, inverse, voxels = _first_subsample(points, voxel_size, lengths)
        return Subsampled(points[rows], sub_lengths, inverse), voxels
    lo, hi = _cloud_bounds(points, lengths)
    cells, local, first_of, flags = _first_points(points, lo, voxel_size, lengths, True)
    rank, inverse, _ = _output_rows(first_of, flags)
    with _warp.scoped(points) as wdevice:
        members = _members(local, cells, inverse, voxel_size)
        if mode == "center_nearest":
            best_d2 = torch.full((n,), math.inf, dtype=torch.float32, device=device)
            best_idx = torch.full((n,), INT32_MAX, dtype=torch.int32, device=device)
            w_best_d2 = _warp.to_arg(best_d2)
            wp.launch(K.nearest_center_distance, n, device=wdevice, inputs=[members, w_best_d2])
            wp.launch(K.nearest_center_index, n, device=wdevice, inputs=[members, w_best_d2, _warp.to_arg(best_idx)])
            sub_lengths, s, voxels = _read_sizes(rank, lo, hi, voxel_size, lengths)
            return Subsampled(points[best_idx[:s].long()], sub_lengths, inverse), voxels
        finish = _accumulate(members, first_of, no_limit(wdevice), wdevice)
        sub_lengths, s, voxels = _read_sizes(rank, lo, hi, voxel_size, lengths)
        out = torch.empty((s, 3), dtype=points.dtype, device=device)
        finish(lo, lengths, out)
    return Subsampled(out, sub_lengths, inverse), voxels


def _accumulate(members: K.Members, first_of: torch.Tensor, limit: wp.array, wdevice: str):
    """Launch the barycentre sums over ``members``' points; returns ``finish(lo, lengths, out)``, which launches
    the barycentres into ``out`` (each cloud's rows, ``lo`` its lower bounds; the sums stay held by it). Call both
    within a Warp scope on ``wdevice``."""
    n, device = first_of.shape[0], first_of.device
    w_first_of = _warp.to_arg(first_of)
    sums, counts = torch.zeros((n, 3), dtype=torch.float32, device=device), torch.zeros(n, device=device)
    w_sums, w_counts = _warp.to_warp(sums, wp.vec3), _warp.to_warp(counts)  # views: they hold the sums for finish
    wp.launch(K.accumulate_offsets, n, device=wdevice, inputs=[members, w_first_of, w_sums, w_counts, limit])

    def finish(lo: torch.Tensor, lengths: list[int], out: torch.Tensor) -> None:
        vec = _warp.vec3_type(out.dtype)
        w_out, w_lo = _warp.to_arg(out, vec), _warp.to_arg(lo, vec)
        for b, (s0, s1) in enumerate(zip(offsets(lengths), offsets(lengths)[1:], strict=False)):
            if s1 > s0:
                wp.launch(K.OVERLOADS[vec].finish_barycenter, s1 - s0, device=wdevice,
                          inputs=[members, s0, w_lo, b, w_first_of, w_sums, w_counts, w_out, limit])

    return finish


def barycenters_within(points: torch.Tensor, count: torch.Tensor, lo: torch.Tensor, voxel_size: float,
                       out: torch.Tensor) -> torch.Tensor:
    """Unchecked and graph-ready (no host read, no allocation that depends on a count): the ``"barycenter"``
    subsample of the first ``count[0]`` rows of one float32 cloud ``points [C, 3]`` (contiguous; ``count`` int64
    ``[1]`` and their lower bound ``lo [1, 3]`` on its device) written to ``out [C', 3]`` float32: its first
    ``min(S, C')`` rows, the rest zero, as :func:`subsample` orders them. Returns ``S`` (int64 ``[1]``), the
    voxels, which exceed ``C'`` when the subsample outgrows ``out``."""
    with _warp.scoped(points) as wdevice:
        limit = _warp.to_warp(count)
        cells, local, first_of, flags = _first_points(points, lo, voxel_size, [points.shape[0]], True, limit)
        rank, inverse, _ = _output_rows(first_of, flags, limit)
        finish = _accumulate(_members(local, cells, inverse, voxel_size), first_of, limit, wdevice)
        out.zero_()
        finish(lo, [points.shape[0]], out)
    return rank[count]
