"""Normal and curvature estimation by neighbourhood PCA."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
import warp as wp

from .. import _warp
from .._checks import check_points, check_positive, check_vector3
from ..kernels import normals as K
from .neighbors import check_table, knn_search, radius_search

DEFAULT_NEIGHBORS = 30


class Normals(NamedTuple):
    """``normals [N, 3]`` (unit, or zero where undefined) and ``curvature [N]`` (``λ_min / Σλ`` in [0, 1/3])."""

    normals: torch.Tensor
    curvature: torch.Tensor


def neighborhoods(points: torch.Tensor, radius: float | None, k: int) -> torch.Tensor:
    """``[N, k]`` int64 neighbour rows (self included, padded with ``N``): kNN, or the nearest ``k`` within
    ``radius`` when given."""
    n = points.shape[0]
    if radius is None:
        return knn_search(points, points, k, [n], [n])[0]
    return radius_search(points, points, radius, k, [n], [n])[0]


def normals_from_neighbors(
    points: torch.Tensor, neighbors: torch.Tensor, viewpoint: tuple[float, float, float]
) -> Normals:
    """Unchecked core of :func:`estimate_normals` on given neighbourhoods (rows padded with ``N``)."""
    p64 = points.double().contiguous()
    normals = torch.empty_like(p64)
    curvature = torch.empty(points.shape[0], dtype=torch.float64, device=points.device)
    if points.shape[0]:
        with _warp.scoped(p64) as device:
            wp.launch(K.pca_normals, points.shape[0], device=device, inputs=[
                _warp.to_warp(p64, wp.vec3d), _warp.to_warp(neighbors.contiguous()), wp.vec3d(*viewpoint),
                _warp.to_warp(normals, wp.vec3d), _warp.to_warp(curvature),
            ])
    return Normals(normals.to(points.dtype), curvature.to(points.dtype))


def normals_within(points: torch.Tensor, radius: float, k: int) -> torch.Tensor:
    """Unchecked: ``[N, 3]`` unit normals of ``points`` from their ``k`` nearest neighbours within ``radius``,
    oriented toward the origin (the sensor, for a sweep in its own frame)."""
    return normals_from_neighbors(points, neighborhoods(points, radius, k), (0.0, 0.0, 0.0)).normals


def estimate_normals(
    points: torch.Tensor,
    radius: float | None = None,
    k: int | None = None,
    viewpoint: Sequence[float] | torch.Tensor = (0.0, 0.0, 0.0),
) -> Normals:
    """Unit normals and curvature from the PCA of each point's neighbourhood.

    The neighbourhood holds the point itself and its nearest neighbours: the ``k`` nearest (default 30)
    or, with ``radius``, the nearest ``k`` within ``radius`` (Open3D's hybrid search). Covariances and the
    eigen-decomposition are float64. Normals point towards ``viewpoint`` (the sensor origin by default).

    Args:
        points: ``[N, 3]`` float32/float64, on ``cpu`` or ``cuda``.
        radius: optional neighbourhood radius (> 0).
        k: neighbours per point (> 0; default 30); ``12·N·k`` bytes at most ``MEMORY_LIMIT`` (2 GiB).
        viewpoint: 3 finite numbers, the point every normal faces.

    Returns:
        :class:`Normals` ``(normals [N, 3], curvature [N])`` in the points' dtype and device; a point with
        fewer than 3 neighbours gets a zero normal and zero curvature.
    """
    check_points("points", points)
    radius = None if radius is None else check_positive("radius", radius)
    k = DEFAULT_NEIGHBORS if k is None else check_positive("k", k, integer=True)
    check_table("k", k, points.shape[0])
    viewpoint = check_vector3("viewpoint", viewpoint)
    return normals_from_neighbors(points, neighborhoods(points, radius, k), viewpoint)
