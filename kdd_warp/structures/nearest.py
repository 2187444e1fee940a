"""Nearest neighbour within a radius against fixed points, queried many times by moving queries (ICP).

:class:`NearestIndex` builds two :class:`~kdd_warp.kernels.cellgrid.CellGrid` over the points once, of cells
``radius`` (cold searches) and ``radius / 2`` (searches started from a previous answer). A
:class:`NearestCache` carries each query's last answer between calls, so an answer that provably still holds
is not searched again (``cellgrid.nearest_cached``). Kernels call ``nearest_cached`` on an index's and a cache's
``view``; Python callers use :meth:`NearestIndex.query`. Distances are
float32, ties go to the lower row; the answers never depend on the cache.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import warp as wp

from .. import _warp
from ..kernels import cellgrid as K

_MIN_BUCKETS = 1024


class Nearest(NamedTuple):
    """Each query's nearest point within the radius: ``index`` ``[M]`` int64 (``-1`` where none) and its squared
    distance ``d2`` ``[M]`` float32 (meaningless where none)."""

    index: torch.Tensor
    d2: torch.Tensor


def bucket_count(n: int) -> int:
    """The buckets of a cell grid over ``n`` points: a power of two ``>= 2n`` (and ``>= 1024``)."""
    return max(_MIN_BUCKETS, 1 << (2 * max(n, 1) - 1).bit_length())


def cell_grid(points: torch.Tensor, cell: float) -> K.CellGrid:
    """A :class:`~kdd_warp.kernels.cellgrid.CellGrid` of ``cell`` over float32 contiguous ``points`` (its Warp
    arrays hold the tensors they view)."""
    n, device = points.shape[0], points.device
    buckets = bucket_count(n)
    bucket = torch.empty(n, dtype=torch.int32, device=device)
    if n:
        with _warp.scoped(points) as wdevice:
            wp.launch(K.point_buckets, n, device=wdevice,
                      inputs=[_warp.to_warp(points, wp.vec3), 1.0 / cell, buckets - 1, _warp.to_warp(bucket)])
    return sorted_grid(points, bucket, buckets - 1, cell)


def sorted_grid(points: torch.Tensor, bucket: torch.Tensor, mask: int, cell: float, boxes: bool = True) -> K.CellGrid:
    """The :class:`~kdd_warp.kernels.cellgrid.CellGrid` of ``cell`` over float32 contiguous ``points`` whose rows
    fall in ``bucket`` (int32 ``[N]``, each at most ``mask``, or ``mask + 1`` for a row in no bucket: it sorts past
    every real one), with each bucket's bounding box where ``boxes`` (every row in a bucket then; without, the boxes
    are empty: they serve nearest searches only). Graph-ready: no host read."""
    device = points.device
    order = torch.argsort(bucket, stable=True)
    sorted_buckets = bucket.long()[order]
    # bucket b's rows start after the points of lower buckets (bincount would read its size back: a sync on CUDA)
    starts = torch.searchsorted(sorted_buckets, torch.arange(mask + 2, device=device), out_int32=True)
    sorted_points = points[order].contiguous()
    grid = K.CellGrid()
    grid.points, grid.ids, grid.starts = (_warp.to_warp(sorted_points, wp.vec3), _warp.to_warp(order.int()),
                                          _warp.to_warp(starts))
    if boxes:
        rows = sorted_buckets.unsqueeze(1).expand(-1, 3)
        lower = torch.full((mask + 1, 3), float("inf"), device=device).scatter_reduce_(0, rows, sorted_points, "amin")
        upper = torch.full((mask + 1, 3), -float("inf"), device=device).scatter_reduce_(0, rows, sorted_points, "amax")
        grid.lower, grid.upper = _warp.to_warp(lower, wp.vec3), _warp.to_warp(upper, wp.vec3)
    else:
        grid.lower = grid.upper = _warp.to_warp(points[:0], wp.vec3)
    grid.inv_cell, grid.mask = 1.0 / cell, mask
    return grid


class NearestCache:
    """Per-query search state for ``m`` queries on ``device`` (see ``kernels.cellgrid.NearestCache``); fresh, it
    makes every first search cold. ``margin`` (metres) widens searches so later answers can stand unsearched."""

    def __init__(self, m: int, device: torch.device, margin: float):
        self._tensors = (torch.full((m,), -1, dtype=torch.int32, device=device),
                         torch.zeros((m, 3), dtype=torch.float32, device=device),
                         torch.zeros(m, dtype=torch.float32, device=device))
        self.view = K.NearestCache()
        self.view.hint = _warp.to_warp(self._tensors[0])
        self.view.anchor = _warp.to_warp(self._tensors[1], wp.vec3)
        self.view.bound = _warp.to_warp(self._tensors[2])
        self.view.margin = float(margin)


class NearestIndex:
    """Nearest-within-``radius`` index over ``points`` (``[N, 3]`` float, any device), built once; unchecked:
    internal callers validate. ``view`` (a :class:`~kdd_warp.kernels.cellgrid.NearestIndex`: the float32 points
    in their original order and the two grids) serves kernels that query it directly."""

    def __init__(self, points: torch.Tensor, radius: float):
        self.radius = float(radius)
        self.n = points.shape[0]
        points = points.float().contiguous()
        self.view = K.NearestIndex()
        self.view.coarse = cell_grid(points, self.radius)
        self.view.fine = cell_grid(points, 0.5 * self.radius)
        self.view.points = _warp.to_warp(points, wp.vec3)
        self.view.radius = self.radius

    def cache(self, m: int, device: torch.device) -> NearestCache:
        """A fresh :class:`NearestCache` for ``m`` queries, margin a tenth of the radius."""
        return NearestCache(m, device, 0.1 * self.radius)

    def query(self, queries: torch.Tensor, cache: NearestCache | None = None) -> Nearest:
        """Each query's nearest point within the radius, a :class:`Nearest` ``(index, d2)``. ``cache`` (from
        :meth:`cache`, for these ``M`` queries, e.g. at their previous positions) only saves work, and is updated."""
        q32 = queries.float().contiguous()
        m = q32.shape[0]
        index = torch.full((m,), -1, dtype=torch.int64, device=q32.device)
        d2 = torch.empty(m, dtype=torch.float32, device=q32.device)
        cache = self.cache(m, q32.device) if cache is None else cache
        if m and self.n:
            with _warp.scoped(q32) as wdevice:
                wp.launch(K.nearest_query, m, device=wdevice,
                          inputs=[self.view, cache.view, _warp.to_warp(q32, wp.vec3), _warp.to_warp(index),
                                  _warp.to_warp(d2)])
        return Nearest(index, d2)
