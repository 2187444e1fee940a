"""The TCKDD pyramid of one cloud at fixed level capacities, built on the device with no host read and no allocation
that depends on a count: what :class:`~.graphed.GraphedNetwork` captures with the network in one graph.

The cloud sits in the first ``count[0]`` rows of an input buffer; level ``l`` is a buffer of ``capacities[l]`` rows,
its first ``real[l]`` points (:func:`~kdd_warp.ops.subsample.barycenters_within`) and then zero rows; its neighbour
tables come from ``kernels/pyramid.py`` (cell grids built from the device count, of the level's radius and, for the
pooling rows, of the next level's; the searches in ``ops.neighbors``' local frames and order). The result is
:meth:`~.pyramid.Pyramid.padded` of :func:`~.pyramid.build_pyramid`'s pyramid, the same values, while every level
fits its capacity; the true level sizes come back with the input's bounds in one summary, which the caller reads
once to check both.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import warp as wp

from .. import _warp
from ..kernels import cellgrid
from ..kernels import pyramid as K
from ..ops.subsample import barycenters_within
from ..structures.nearest import bucket_count, sorted_grid
from .pyramid import LEVELS, UPSAMPLE_REACH, Preset, Pyramid


class Padded(NamedTuple):
    """A padded pyramid and its ``summary`` (float64 ``[LEVELS + 6]`` on the device): each level's true size (above
    its capacity when the level outgrew it), then the input's lower and upper bounds."""

    pyramid: Pyramid
    summary: torch.Tensor


def _masked_bounds(points: torch.Tensor, count: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(lower [1, 3], upper [1, 3])`` of the first ``count[0]`` rows (row 0 stands in for the rest)."""
    real = (torch.arange(points.shape[0], device=points.device) < count)[:, None]
    lo, hi = torch.aminmax(torch.where(real, points, points[:1]), dim=0)
    return lo[None], hi[None]


def build_padded(points: torch.Tensor, count: torch.Tensor, preset: Preset, capacities: list[int]) -> Padded:
    """Unchecked: the :class:`Padded` pyramid of the first ``count[0]`` (int64 ``[1]``) rows of ``points [C, 3]``
    (float32, contiguous), level ``l`` at ``capacities[l]`` rows."""
    levels, counts, sizes, frames = [], [], [], []
    lo, hi = input_bounds = _masked_bounds(points, count)
    source = points
    for level, capacity in enumerate(capacities):
        out = torch.empty((capacity, 3), dtype=torch.float32, device=points.device)
        size = barycenters_within(source, count, lo, preset.voxel_size * 2**level, out)
        count = size.clamp(max=capacity)
        lo, hi = _masked_bounds(out, count)
        levels.append(out)
        counts.append(count)
        sizes.append(size)
        frames.append(0.5 * (lo.double() + hi.double()))  # ops.neighbors' origin: the support box's centre
        source = out
    with _warp.scoped(points) as device:
        grids: dict[tuple[int, int], cellgrid.CellGrid] = {}

        def grid(level: int, scale: int) -> cellgrid.CellGrid:
            """Level ``level``'s cell grid of the radius of level ``scale`` (its own, or the next one's: the pooling
            rows' radius), made once."""
            if (level, scale) not in grids:
                cloud, cell = levels[level], preset.radius_at(scale)
                buckets = bucket_count(cloud.shape[0])
                local = torch.empty_like(cloud)
                bucket = torch.empty(cloud.shape[0], dtype=torch.int32, device=cloud.device)
                wp.launch(K.local_buckets, cloud.shape[0], device=device,
                          inputs=[_warp.to_warp(cloud, wp.vec3), _warp.to_warp(counts[level]),
                                  _warp.to_warp(frames[level], wp.vec3d), 1.0 / cell, buckets - 1,
                                  _warp.to_warp(local, wp.vec3), _warp.to_warp(bucket)])
                grids[level, scale] = sorted_grid(local, bucket, buckets - 1, cell, boxes=False)
            return grids[level, scale]

        def table(support: int, scale: int, query: int | None, radius: float, width: int) -> torch.Tensor:
            """The ``[capacities[query], width]`` rows of level ``query``'s points (None: the supports' own) in
            level ``support``'s grid of level ``scale``'s radius; the queries taken in their own grid's order."""
            rows_of = support if query is None else query
            out = torch.empty((capacities[rows_of], width), dtype=torch.int64, device=points.device)
            queries = levels[support][:0] if query is None else levels[query]
            order = grid(rows_of, rows_of).ids
            kernel = K.RADIUS_ROWS[next(c for c in K.ROW_CAPACITIES if c >= width)]
            wp.launch(kernel, capacities[rows_of], device=device,
                      inputs=[grid(support, scale), _warp.to_warp(queries, wp.vec3), order,
                              _warp.to_warp(counts[rows_of]), _warp.to_warp(frames[support], wp.vec3d), radius,
                              capacities[support], _warp.to_warp(out)])
            return out

        limits = preset.neighbor_limits
        neighbors = [table(l, l, None, preset.radius_at(l), limits[l]) for l in range(LEVELS)]
        pools = [table(l, l + 1, l + 1, preset.radius_at(l + 1), limits[l + 1]) for l in range(LEVELS - 1)]
        upsamples = [table(l + 1, l + 1, l, UPSAMPLE_REACH * preset.voxel_size * 2 ** (l + 1), 1)
                     for l in range(LEVELS - 1)]
    real = torch.cat(counts)
    summary = torch.cat([torch.cat(sizes).double(), *(b.double().flatten() for b in input_bounds)])
    return Padded(Pyramid(levels, [[c] for c in capacities], neighbors, pools, upsamples, real), summary)

