"""Radius and k-nearest-neighbour search on a Warp hash grid.

Both ops take stacked batches (``lengths``): a query only sees the supports of its own cloud. Neighbour
indices are global rows of ``supports``, padded with ``N = len(supports)`` (the KPConv convention).
Distances are computed in float32 from the float32 coordinates.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import warp as wp

from .. import _frame, _warp
from .._checks import (
    check_bool,
    check_lengths,
    check_memory,
    check_points,
    check_positive,
    check_same_device,
    offsets,
)
from ..kernels import hashgrid as K

_GRIDS: dict[tuple[str, int, int, int, int], wp.HashGrid] = {}  # (device, level, dims): least recently used first
GRID_CACHE_SIZE = 32  # grids kept for reuse (a TCKDD pyramid's 14 searches use 10 shapes each sweep) ...
GRID_CACHE_BUCKETS = 1 << 25  # ... within this many buckets in all (8 bytes each)
_INDEX_BUCKETS = 2**22
_PILOT_QUERIES = 32
_PILOT_SUPPORTS = 8192
_PILOT_SUPPORTS_MAX = 2**20
_PILOT_FACTOR = 1.25
TABLE_ENTRY_BYTES = 12  # an int64 index and a float32 squared distance per neighbour slot
KERNEL_SORT_DEVICES = ("cpu",)  # where the query kernels sort their rows; elsewhere one torch sort of packed keys
SORT_CHUNK_ENTRIES = 1 << 23  # table entries per packed-key sort (its keys, values and indices: 192 MiB)


class RadiusRows(NamedTuple):
    """:func:`radius_search`'s table: ``indices [M, H]`` int64 (padded with ``N``), ``sq_distances [M, H]`` float32
    (``inf`` where padded), ``counts [M]`` int64 supports within the radius."""

    indices: torch.Tensor
    sq_distances: torch.Tensor
    counts: torch.Tensor


class RadiusCounts(NamedTuple):
    """:func:`radius_neighbors` with ``return_counts``: ``indices [M, H]`` int64 and ``counts [M]`` int64."""

    indices: torch.Tensor
    counts: torch.Tensor


class KNNRows(NamedTuple):
    """:func:`knn_search`'s table: ``indices [M, k]`` int64 and float32 ``sq_distances [M, k]``."""

    indices: torch.Tensor
    sq_distances: torch.Tensor


class KNN(NamedTuple):
    """:func:`knn`'s result: ``indices [M, k]`` int64 and Euclidean ``distances [M, k]`` (the queries' dtype)."""

    indices: torch.Tensor
    distances: torch.Tensor


def _pow2(v: float) -> int:
    return 1 << max(0, math.ceil(math.log2(max(v, 1.0))))


def support_bounds(supports: list[tuple[torch.Tensor, list[int]]], name: str = "supports") -> list[list]:
    """For each ``(points, lengths)`` of ``supports``, each cloud's :func:`~kdd_warp._frame.bounds` (None for an
    empty cloud), in one host read for all: what :func:`radius_search` reads, for a caller that searches several
    stacks of supports (e.g. every level of a pyramid)."""
    clouds = [[points[a:b] for a, b in zip(offsets(lengths), offsets(lengths)[1:], strict=False)]
              for points, lengths in supports]
    found = iter(_frame.many_bounds([c for stack in clouds for c in stack if c.shape[0]], name))
    return [[next(found) if c.shape[0] else None for c in stack] for stack in clouds]


def _local_clouds(queries: torch.Tensor, supports: torch.Tensor, query_lengths: list[int],
                  support_lengths: list[int], same: bool,
                  bounds: list | None = None) -> tuple[torch.Tensor, torch.Tensor, list[list[float]]]:
    """float32 ``(queries, supports)``, each cloud minus its support cloud's box centre (in float64), and each
    support cloud's box size (:func:`support_bounds`: one host read, which also checks the supports finite, unless
    the caller gives them). Query rows of a cloud without supports are left unset (never queried)."""
    s32 = torch.empty(supports.shape, dtype=torch.float32, device=supports.device)
    q32 = s32 if same else torch.empty(queries.shape, dtype=torch.float32, device=queries.device)
    if bounds is None:
        bounds = support_bounds([(supports, support_lengths)], "queries" if same else "supports")[0]
    extents = []
    for q0, q1, s0, s1, box in zip(offsets(query_lengths), offsets(query_lengths)[1:],
                                   offsets(support_lengths), offsets(support_lengths)[1:], bounds, strict=False):
        if s1 == s0:
            extents.append([0.0, 0.0, 0.0])
            continue
        lo, hi = box
        origin = _frame.centre(lo, hi)
        _frame.local(supports[s0:s1], origin, out=s32[s0:s1])
        if not same:
            _frame.local(queries[q0:q1], origin, out=q32[q0:q1])
        extents.append([b - a for a, b in zip(lo, hi, strict=True)])
    return q32, s32, extents


def _grid_dims(extent: list[float], n_points: int, cell: float, budget: int | None = None) -> list[int]:
    """Hash-grid dimensions for a cloud of bounding box ``extent`` at cell size ``cell`` within ``budget``
    buckets (default: see :func:`_grid`)."""
    dims = [_pow2(e / cell + 1.0) for e in extent]
    if budget is None:
        budget = min(2**22, max(2**12, _pow2(4 * n_points)))
    while dims[0] * dims[1] * dims[2] > budget:
        dims[dims.index(max(dims))] //= 2
    return dims


def _grid(device: str, extent: list[float], n_points: int, cell: float, level: int = 0) -> wp.HashGrid:
    """A cached hash grid whose dimensions follow the cloud's extent in cells.

    Warp hashes a cell by its coordinates modulo the grid dimensions, so a grid much smaller than the
    cloud (in cells) folds distant cells onto one bucket; a flat LiDAR scan with few z-cells would fold
    badly into a cubic grid. Dimensions are powers of two, ``≥`` the extent in cells where the bucket
    budget (``4N``, clamped to [2¹², 2²²]) allows, the largest axis halved first otherwise. The grids of one kNN
    search's growth ``level`` s are kept apart (their dimensions may coincide).
    """
    key = (device, level, *_grid_dims(extent, n_points, cell))
    grid = _GRIDS.pop(key, None)
    if grid is None:
        grid = wp.HashGrid(*key[2:], device=device)
        while _GRIDS and (len(_GRIDS) >= GRID_CACHE_SIZE
                          or sum(math.prod(k[2:]) for k in _GRIDS) + math.prod(key[2:]) > GRID_CACHE_BUCKETS):
            _GRIDS.pop(next(iter(_GRIDS)))
    _GRIDS[key] = grid
    return grid


def _outputs(m: int, h: int, pad: int, device: torch.device, filled: bool = True) -> RadiusRows:
    """An empty neighbour table (padded rows, zero counts); unset with ``filled=False`` when the query kernel
    writes every row."""
    if not filled:
        return RadiusRows(torch.empty((m, h), dtype=torch.int64, device=device),
                          torch.empty((m, h), dtype=torch.float32, device=device),
                          torch.empty(m, dtype=torch.int64, device=device))
    idx = torch.full((m, h), pad, dtype=torch.int64, device=device)
    d2 = torch.full((m, h), math.inf, dtype=torch.float32, device=device)
    counts = torch.zeros(m, dtype=torch.int64, device=device)
    return RadiusRows(idx, d2, counts)


def _every_row_queried(query_lengths: list[int], support_lengths: list[int]) -> bool:
    """Whether each cloud with queries has supports (then the query kernels write every row of the table)."""
    return all(s > 0 for q, s in zip(query_lengths, support_lengths, strict=True) if q > 0)


def _warp_rows(table: RadiusRows, pad: int, sort: bool = True) -> K.Rows:
    rows = K.Rows()
    rows.idx, rows.d2, rows.counts = (_warp.to_warp(t) for t in table)
    rows.pad, rows.sort = pad, int(sort)
    return rows


def _sorts_in_kernel(device: torch.device) -> bool:
    return device.type in KERNEL_SORT_DEVICES


class QueryKernels(NamedTuple):
    """The query kernels for a table width and whether they leave its rows sorted."""

    radius_query: wp.Kernel
    radius_query_self: wp.Kernel
    sorted: bool


def query_kernels(width: int, device: torch.device) -> QueryKernels:
    """Rows of at most ``max(LOCAL_CAPACITIES)`` neighbours: the thread-local heap kernels of the smallest capacity
    that holds ``width`` (always sorted); wider rows: the heap in the rows, sorted in the kernel on
    ``KERNEL_SORT_DEVICES``."""
    capacity = next((c for c in K.LOCAL_CAPACITIES if c >= width), None)
    if capacity is not None:
        return QueryKernels(*K.LOCAL_KERNELS[capacity], True)
    return QueryKernels(K.radius_query, K.radius_query_self, _sorts_in_kernel(device))


def sort_rows(table: RadiusRows) -> None:
    """Sort each row of a table of max-heaps ascending by (squared distance, index), in place: a row sort of
    int64 keys ``bits(d²) << 32 | index`` (non-negative float32 bits order as integers; indices are < 2³¹), by
    chunks of ``SORT_CHUNK_ENTRIES``."""
    m, h = table.indices.shape
    rows = max(1, SORT_CHUNK_ENTRIES // max(h, 1))
    for r0 in range(0, m, rows):
        idx, d2 = table.indices[r0:r0 + rows], table.sq_distances[r0:r0 + rows]
        keys = ((d2.view(torch.int32).to(torch.int64) << 32) | idx).sort(dim=1).values
        idx.copy_(keys & 0xFFFFFFFF)
        d2.copy_((keys >> 32).to(torch.int32).view(torch.float32))


def _support_cloud(grid: wp.HashGrid, points: wp.array, offset: int,
                   levels: list[tuple[wp.HashGrid, float]] = ()) -> K.Supports:
    """The kernels' view of one cloud's supports; a kNN search's coarser ``levels`` (grid, cell) too."""
    supports = K.Supports()
    supports.grid, supports.points, supports.offset = grid.id, points, offset
    if levels:
        pad = K.MAX_LEVELS - len(levels)
        supports.levels = K.GrowthGrids(*(level.id for level, _ in levels), *[0] * pad)
        supports.level_cells = K.LevelCells(*(cell for _, cell in levels), *[0.0] * pad)
        supports.growth = len(levels)
    return supports


def _check_inputs(queries, supports, query_lengths, support_lengths):
    """Checked arguments; the supports' finiteness and coordinate range are checked by the search itself, from the
    bounds it reads (the queries' too when they are the supports, cloud by cloud)."""
    check_points("queries", queries, finite=False)
    if supports is not queries:
        check_points("supports", supports, finite=False)
    device = check_same_device(queries=queries, supports=supports)
    q_len = check_lengths("query_lengths", query_lengths, queries.shape[0], device)
    s_len = check_lengths("support_lengths", support_lengths, supports.shape[0], device)
    if len(q_len) != len(s_len):
        raise ValueError(
            f"query_lengths has {len(q_len)} clouds but support_lengths has {len(s_len)}"
        )
    if queries.shape[0] and not (supports is queries and q_len == s_len):
        _frame.bounds(queries, "queries")
    if supports.shape[0] and queries.shape[0] == 0:  # no search runs: its bounds check would not either
        _frame.bounds(supports, "supports")
    return q_len, s_len


def check_table(name: str, width: int, queries: int) -> None:
    """Refuse a ``[queries, width]`` neighbour table over :data:`~kdd_warp._limits.MEMORY_LIMIT` before allocating."""
    check_memory(f"the [{queries}, {width}] neighbour table", queries * width * TABLE_ENTRY_BYTES,
                 f"{name}={width} for {queries} queries")


def radius_search(
    queries: torch.Tensor,
    supports: torch.Tensor,
    radius: float,
    max_neighbors: int,
    query_lengths: list[int],
    support_lengths: list[int],
    exact_counts: bool = False,
    bounds: list | None = None,
) -> RadiusRows:
    """Unchecked core of :func:`radius_neighbors`: :class:`RadiusRows` ``(indices, sq_distances, counts)``.

    Counts are exact with ``exact_counts``; otherwise a count ``>= max_neighbors`` may be a lower bound
    (dense neighbourhoods stop at half the radius once they hold ``max_neighbors`` points). ``bounds``: the
    supports' :func:`support_bounds`, when the caller has read them (else read here)."""
    n = supports.shape[0]
    if n == 0 or queries.shape[0] == 0:
        return _outputs(queries.shape[0], max_neighbors, n, queries.device)
    table = _outputs(queries.shape[0], max_neighbors, n, queries.device,
                     filled=not _every_row_queried(query_lengths, support_lengths))
    same = supports is queries and query_lengths == support_lengths
    kernels = query_kernels(max_neighbors, queries.device)
    q32, s32, extents = _local_clouds(queries, supports, query_lengths, support_lengths, same, bounds)
    with _warp.scoped(q32) as device:
        wq, ws, rows = _warp.to_warp(q32, wp.vec3), _warp.to_warp(s32, wp.vec3), _warp_rows(table, n, kernels.sorted)
        for q0, q1, s0, s1, box in zip(
            offsets(query_lengths), offsets(query_lengths)[1:],
            offsets(support_lengths), offsets(support_lengths)[1:], extents, strict=False,
        ):
            if q1 == q0 or s1 == s0:
                continue
            grid = _grid(device, box, s1 - s0, radius)
            grid.build(ws[s0:s1], radius)
            cloud = _support_cloud(grid, ws, s0)
            if same:
                wp.launch(kernels.radius_query_self, q1 - q0, device=device,
                          inputs=[cloud, radius, int(exact_counts), 0, 0.0, rows])
            else:
                wp.launch(kernels.radius_query, q1 - q0, device=device,
                          inputs=[wq, q0, cloud, radius, int(exact_counts), 0, 0.0, rows])
    if not kernels.sorted:
        sort_rows(table)
    return table


def radius_neighbors(
    queries: torch.Tensor,
    supports: torch.Tensor,
    radius: float,
    max_neighbors: int,
    query_lengths: torch.Tensor | None = None,
    support_lengths: torch.Tensor | None = None,
    return_counts: bool = False,
):
    """The nearest ``max_neighbors`` supports within ``radius`` of each query.

    Args:
        queries: ``[M, 3]`` float32/float64, on ``cpu`` or ``cuda``.
        supports: ``[N, 3]``, same device.
        radius: search radius (> 0, Euclidean, inclusive).
        max_neighbors: row width ``H`` (> 0); the table takes ``12·M·H`` bytes, at most ``MEMORY_LIMIT``
            (2 GiB), else ``ValueError`` before allocating.
        query_lengths, support_lengths: optional ``[B]`` int tensors splitting a stacked batch.
        return_counts: also return the number of supports within the radius, before truncation.

    Returns:
        ``[M, H]`` int64 global support rows sorted by distance (ties by lower index), padded with ``N``;
        with ``return_counts`` :class:`RadiusCounts` ``(indices, counts [M] int64)``. Tensors are on the input
        device.
    """
    q_len, s_len = _check_inputs(queries, supports, query_lengths, support_lengths)
    radius = _frame.check_scalar_limit("radius", check_positive("radius", radius), _frame.COORDINATE_LIMIT)
    max_neighbors = check_positive("max_neighbors", max_neighbors, integer=True)
    check_table("max_neighbors", max_neighbors, queries.shape[0])
    return_counts = check_bool("return_counts", return_counts)
    table = radius_search(queries, supports, radius, max_neighbors, q_len, s_len, return_counts)
    return RadiusCounts(table.indices, table.counts) if return_counts else table.indices


def _pilot_radius(queries: torch.Tensor, supports: torch.Tensor, k: int, floor: float) -> float:
    """A first kNN radius: 1.25× the median k-th neighbour distance of a few queries, from a subsample; the
    queries short of ``k`` grow it by doubling shells (a larger first radius costs every query more candidates
    than the shells cost the few: measured on a LiDAR scan and a uniform slab). The subsample keeps at least 4
    points per k nearest (so the k-th distance is not a 1st-of-a-sparser-cloud overestimate on big clouds)."""
    m = min(_PILOT_QUERIES, queries.shape[0])
    n = min(supports.shape[0], max(_PILOT_SUPPORTS, min(_PILOT_SUPPORTS_MAX, math.ceil(4 * supports.shape[0] / k))))
    qi = torch.linspace(0, queries.shape[0] - 1, m, device=queries.device).long()
    si = torch.linspace(0, supports.shape[0] - 1, n, device=supports.device).long()
    kk = min(n, max(1, round(k * n / supports.shape[0])))
    d = torch.cdist(queries[qi].float(), supports[si].float())
    kth = d.topk(kk, dim=1, largest=False).values[:, -1].median().item()  # kthvalue took 0.77 ms at 1 M points (H200)
    return max(_PILOT_FACTOR * kth, floor)


def growth_cells(radius: float, diagonal: float) -> list[float]:
    """The cells of a kNN search's coarser grids: ``2r, 4r, 8r`` (the shells most rows need), then 8× coarser
    until one spans the cloud's ``diagonal`` (an isolated query's shells then scan few cells of few points; at most
    ``kernels.hashgrid.MAX_LEVELS``)."""
    cells = [2.0 * radius, 4.0 * radius, 8.0 * radius]
    while cells[-1] < diagonal and len(cells) < K.MAX_LEVELS:
        cells.append(8.0 * cells[-1])
    return cells


def _levels(device: str, box: list[float], n: int, radius: float, points: wp.array,
            diagonal: float) -> tuple[wp.HashGrid, list[tuple[wp.HashGrid, float]]]:
    """A kNN search's grids over ``points`` (each its own cached grid): cells of ``radius``, and its growing
    shells' coarser ones with their cells (:func:`growth_cells`)."""
    cells = [radius, *growth_cells(radius, diagonal)]
    grids = [_grid(device, box, n, cell, level) for level, cell in enumerate(cells)]
    for grid, cell in zip(grids, cells, strict=True):
        grid.build(points, cell)
    return grids[0], list(zip(grids[1:], cells[1:], strict=True))


def knn_search(
    queries: torch.Tensor,
    supports: torch.Tensor,
    k: int,
    query_lengths: list[int],
    support_lengths: list[int],
) -> KNNRows:
    """Unchecked core of :func:`knn`: :class:`KNNRows` ``(indices, sq_distances)``.

    Radius search with a growing radius, in one launch a cloud: a query that finds ``k`` supports within ``r``
    holds its exact ``k`` nearest; the others add the shell ``r < d <= 2r`` (on a grid of cells ``2r``, coarser
    ones for far shells: :func:`growth_cells`) and repeat.
    Every support of a cloud lies within ``reach = ‖q‖ + diagonal / 2`` of the query (local frame: the support
    box's centre is the origin), so the radius stops growing only once it passes ``reach``, where each row holds
    ``min(k, cloud size)`` supports: rows are complete for any query position.
    """
    n = supports.shape[0]
    table = _outputs(queries.shape[0], k, n, queries.device,
                     filled=n == 0 or not _every_row_queried(query_lengths, support_lengths))
    same = supports is queries and query_lengths == support_lengths
    kernels = query_kernels(k, queries.device)
    q32, s32, extents = _local_clouds(queries, supports, query_lengths, support_lengths, same)
    with _warp.scoped(q32) as device:
        wq, ws, rows = _warp.to_warp(q32, wp.vec3), _warp.to_warp(s32, wp.vec3), _warp_rows(table, n, kernels.sorted)
        bounds = zip(offsets(query_lengths), offsets(query_lengths)[1:],
                     offsets(support_lengths), offsets(support_lengths)[1:], extents, strict=False)
        for q0, q1, s0, s1, box in bounds:
            if q1 == q0 or s1 == s0:
                continue
            diagonal = math.sqrt(sum(e * e for e in box))
            radius = _pilot_radius(q32[q0:q1], s32[s0:s1], k, floor=1e-6 * (1.0 + diagonal))
            grid, levels = _levels(device, box, s1 - s0, radius, ws[s0:s1], diagonal)
            cloud = _support_cloud(grid, ws, s0, levels)
            need = min(k, s1 - s0)
            if same:  # threads in the grid's cell order: neighbouring threads share cells
                wp.launch(kernels.radius_query_self, q1 - q0, device=device,
                          inputs=[cloud, radius, 1, need, 0.5 * diagonal, rows])
            else:
                wp.launch(kernels.radius_query, q1 - q0, device=device,
                          inputs=[wq, q0, cloud, radius, 1, need, 0.5 * diagonal, rows])
    if not kernels.sorted and n:
        sort_rows(table)
    return KNNRows(table.indices, table.sq_distances)


def knn(
    queries: torch.Tensor,
    supports: torch.Tensor,
    k: int,
    query_lengths: torch.Tensor | None = None,
    support_lengths: torch.Tensor | None = None,
) -> KNN:
    """The ``k`` nearest supports of each query (Euclidean).

    Args:
        queries: ``[M, 3]`` float32/float64, on ``cpu`` or ``cuda``.
        supports: ``[N, 3]``, same device.
        k: neighbours per query (> 0); the result takes ``12·M·k`` bytes, at most ``MEMORY_LIMIT`` (2 GiB),
            else ``ValueError`` before allocating.
        query_lengths, support_lengths: optional ``[B]`` int tensors splitting a stacked batch.

    Returns:
        :class:`KNN` ``(indices [M, k] int64, distances [M, k])`` sorted by distance (ties by lower index),
        distances in the queries' dtype. Rows are complete whatever the query's position; only a cloud with fewer
        than ``k`` supports pads, each of its rows after its own supports, with ``N`` and ``inf``.
    """
    q_len, s_len = _check_inputs(queries, supports, query_lengths, support_lengths)
    k = check_positive("k", k, integer=True)
    check_table("k", k, queries.shape[0])
    table = knn_search(queries, supports, k, q_len, s_len)
    return KNN(table.indices, table.sq_distances.sqrt().to(queries.dtype))


class SupportIndex:
    """A hash grid over fixed supports for repeated radius queries at one radius (e.g. ICP's target): built once,
    owned by the index (never shared with the grid cache); cells of ``cell`` (default ``radius``; any cell size
    gives the same answers, only the cost changes). Supports and queries are taken relative to the supports' box
    centre ``origin`` (float64) before the float32 cast. Unchecked: internal callers validate."""

    def __init__(self, supports: torch.Tensor, radius: float, cell: float | None = None):
        self.n = supports.shape[0]
        self.radius = float(radius)
        self.cell = self.radius if cell is None else float(cell)
        extent = [0.0, 0.0, 0.0]
        self.origin = [0.0, 0.0, 0.0]
        if self.n:
            lo, hi = _frame.bounds(supports, "supports")
            self.origin, extent = _frame.centre(lo, hi), [b - a for a, b in zip(lo, hi, strict=True)]
        self._supports = _frame.local(supports, self.origin)
        with _warp.scoped(self._supports) as device:
            self._device = device
            self._warp_supports = _warp.to_warp(self._supports, wp.vec3)
            # an index is queried many times: a bucket per cell up to 2^22 (16 MiB), so distant cells rarely share
            self.grid = wp.HashGrid(*_grid_dims(extent, self.n, self.cell, _INDEX_BUCKETS), device=device)
            if self.n:
                self.grid.build(self._warp_supports, self.cell)
            self._cloud = _support_cloud(self.grid, self._warp_supports, 0)

    def query(self, queries: torch.Tensor, max_neighbors: int) -> RadiusRows:
        """:func:`radius_search` of ``queries`` (one cloud) against the indexed supports: :class:`RadiusRows`,
        counts a lower bound once ``>= max_neighbors``."""
        table = _outputs(queries.shape[0], max_neighbors, self.n, queries.device)
        if self.n == 0 or queries.shape[0] == 0:
            return table
        q32 = _frame.local(queries, self.origin)
        with _warp.scoped(q32):
            wp.launch(query_kernels(max_neighbors, queries.device).radius_query, q32.shape[0], device=self._device,
                      inputs=[_warp.to_warp(q32, wp.vec3), 0, self._cloud, self.radius, 0, 0, 0.0,
                              _warp_rows(table, self.n)])
        return table
