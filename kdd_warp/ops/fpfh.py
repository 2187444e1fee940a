"""Fast Point Feature Histograms (33 bins), Open3D's ``compute_fpfh_feature`` on Warp."""

from __future__ import annotations

import torch
import warp as wp

from .. import _warp
from .._checks import check_points, check_positive, check_same_device
from ..kernels import fpfh as K
from .neighbors import check_table, radius_search
from .normals import DEFAULT_NEIGHBORS, neighborhoods, normals_from_neighbors


def fpfh_from_neighbors(points: torch.Tensor, normals: torch.Tensor, neighbors: torch.Tensor) -> torch.Tensor:
    """Unchecked core of :func:`fpfh` on given neighbourhoods (sorted rows, self first, padded with ``N``)."""
    n = points.shape[0]
    p64 = points.double().contiguous()
    n64 = normals.double().contiguous()
    spfh = torch.empty((n, K.FEATURES), dtype=torch.float64, device=points.device)
    out = torch.empty_like(spfh)
    if n:
        with _warp.scoped(p64) as device:
            wp_points, wp_neighbors = _warp.to_warp(p64, wp.vec3d), _warp.to_warp(neighbors.contiguous())
            wp_spfh = _warp.to_warp(spfh)
            wp.launch(K.spfh, n, device=device, inputs=[wp_points, _warp.to_warp(n64, wp.vec3d), wp_neighbors, wp_spfh])
            wp.launch(K.fpfh, (n, K.BLOCKS), device=device,
                      inputs=[wp_points, wp_neighbors, wp_spfh, _warp.to_warp(out)])
    return out.to(points.dtype)


def describe_fpfh(
    points: torch.Tensor, normal_radius: float, feature_radius: float, feature_neighbors: int,
    viewpoint: tuple[float, float, float] = (0.0, 0.0, 0.0), normal_neighbors: int = DEFAULT_NEIGHBORS,
) -> torch.Tensor:
    """Unchecked: ``[N, 33]`` FPFH of ``points`` on their own normals — the normals from the PCA of the nearest
    ``normal_neighbors`` within ``normal_radius`` (facing ``viewpoint``), the histograms over the nearest
    ``feature_neighbors`` within ``feature_radius`` (the one FPFH description of ``register()`` and the odometry's
    FPFH front-end, each with its own radii)."""
    normals = normals_from_neighbors(points, neighborhoods(points, normal_radius, normal_neighbors), viewpoint).normals
    return fpfh_from_neighbors(points, normals, neighborhoods(points, feature_radius, feature_neighbors))


def fpfh(points: torch.Tensor, normals: torch.Tensor, radius: float, max_neighbors: int = 100) -> torch.Tensor:
    """Fast Point Feature Histograms, as Open3D's ``compute_fpfh_feature`` with
    ``KDTreeSearchParamHybrid(radius, max_nn=max_neighbors)``.

    Each point's neighbourhood is its nearest ``max_neighbors`` points within ``radius`` (itself included).
    Its SPFH histograms the Darboux pair features ``(α, φ, θ)`` to its neighbours in 3 × 11 bins (each
    block sums to 100); the FPFH adds the neighbours' SPFHs weighted by ``1 / squared distance``,
    block-normalised to 100. Computed in float64 (neighbour search in float32).

    Args:
        points: ``[N, 3]`` float32/float64, on ``cpu`` or ``cuda``.
        normals: ``[N, 3]`` unit normals, same device (e.g. from :func:`~kdd_warp.estimate_normals`).
        radius: neighbourhood radius (> 0).
        max_neighbors: neighbourhood cap (> 0); ``12·N·max_neighbors`` bytes at most ``MEMORY_LIMIT`` (2 GiB).

    Returns:
        ``[N, 33]`` histograms in the points' dtype and device; zero rows for points without neighbours.
    """
    check_points("points", points)
    check_points("normals", normals)
    check_same_device(points=points, normals=normals)
    if normals.shape[0] != points.shape[0]:
        raise ValueError(f"normals has {normals.shape[0]} rows but points has {points.shape[0]}")
    radius = check_positive("radius", radius)
    max_neighbors = check_positive("max_neighbors", max_neighbors, integer=True)
    check_table("max_neighbors", max_neighbors, points.shape[0])
    n = points.shape[0]
    neighbors = radius_search(points, points, radius, max_neighbors, [n], [n])[0]
    return fpfh_from_neighbors(points, normals, neighbors)
