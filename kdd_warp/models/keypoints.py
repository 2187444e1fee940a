"""Keypoint selection from TCKDD saliency uncertainties (lower = more salient)."""

from __future__ import annotations

import torch

from .._checks import check_int, check_points, check_positive, check_same_device, check_tensor
from ..ops.neighbors import radius_search

METHODS = ("sort", "prob", "nms", "nms_prob")
_FIRST_ROW_WIDTH = 32
NMS_CHUNK_ENTRIES = 1 << 22  # neighbour-table entries per chunk of the wide NMS pass (48 MiB)


def _beaten(score: torch.Tensor, rows: torch.Tensor, neighbors: torch.Tensor) -> torch.Tensor:
    """``[R]``: whether a neighbour of each row has a lower score (ties: the lower index wins); padding never does."""
    padded = torch.cat([score, score.new_full((1,), torch.inf)])
    other, own = padded[neighbors], score[rows, None]
    return ((other < own) | ((other == own) & (neighbors < rows[:, None]))).any(1)


def local_minima(points: torch.Tensor, score: torch.Tensor, radius: float) -> torch.Tensor:
    """Unchecked: indices of points whose score is lower than that of every other point within
    ``radius`` (ties: the lower index wins), via the hash grid. No two of them lie within ``radius``.

    A first pass compares every point with its nearest 32 within ``radius``; only the points that win it and
    have more neighbours are compared with all of them, in chunks of at most ``NMS_CHUNK_ENTRIES`` neighbour
    slots, so memory stays ``O(32·N)`` whatever the density (never ``N×N``)."""
    n = points.shape[0]
    rows = torch.arange(n, device=points.device)
    if n == 0:
        return rows
    neighbors, _, counts = radius_search(points, points, radius, _FIRST_ROW_WIDTH, [n], [n], exact_counts=True)
    beaten = _beaten(score, rows, neighbors)
    undecided = rows[~beaten & (counts > _FIRST_ROW_WIDTH)]
    if undecided.numel():
        width = int(counts[undecided].max())
        step = max(1, NMS_CHUNK_ENTRIES // width)
        for chunk in undecided.split(step):
            wide = radius_search(points[chunk], points, radius, width, [chunk.numel()], [n], exact_counts=True)[0]
            beaten[chunk] = _beaten(score, chunk, wide)
    return rows[~beaten]


def _gumbel_top(score: torch.Tensor, n: int, seed: int) -> torch.Tensor:
    """``n`` rows sampled without replacement with probability proportional to ``exp(-score)``
    (Gumbel-top-k on ``-score``; exact and free of underflow)."""
    g = torch.Generator(device=score.device).manual_seed(seed)
    u = torch.rand(score.shape, generator=g, device=score.device, dtype=torch.float64).clamp(min=1e-300)
    keys = -score.double() - torch.log(-torch.log(u))
    return torch.topk(keys, n).indices


def select_keypoints(
    points: torch.Tensor,
    saliency: torch.Tensor,
    n: int,
    method: str = "sort",
    nms_radius: float | None = None,
    seed: int = 0,
) -> torch.Tensor:
    """Pick up to ``n`` keypoints.

    Args:
        points: ``[N, 3]`` float32/float64 on ``cpu`` or ``cuda``.
        saliency: ``[N]`` finite saliency uncertainties (lower = better), same device.
        n: number of keypoints (>= 0); fewer come back when fewer candidates exist.
        method: ``"sort"`` (lowest first), ``"prob"`` (sampling without replacement, probability
            proportional to ``exp(-saliency)``), ``"nms"`` / ``"nms_prob"`` (the same among the local
            minima of the saliency within ``nms_radius``: no two keypoints closer than it).
        nms_radius: required (> 0) by the NMS methods, unused (but checked when given) by the others. NMS
            memory is ``O(32·N)`` (a chunked radius search, never an ``N×N`` table).
        seed: random seed of the ``prob`` methods (deterministic per device).

    Returns:
        ``[min(n, candidates)]`` int64 row indices on the points' device, best (or first drawn) first.
    """
    check_points("points", points)
    check_tensor("saliency", saliency, ndim=1)
    check_same_device(points=points, saliency=saliency)
    if saliency.shape[0] != points.shape[0]:
        raise ValueError(f"saliency must have one value per point ({points.shape[0]}), got {saliency.shape[0]}")
    n = check_int("n", n, low=0)
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    seed = check_int("seed", seed, 0, 2**63 - 1)
    radius = None if nms_radius is None else check_positive("nms_radius", nms_radius)
    if method.startswith("nms") and radius is None:
        raise ValueError(f"method {method!r} needs nms_radius > 0")
    return keypoint_rows(points, saliency, n, method, radius, seed)


def keypoint_rows(points: torch.Tensor, saliency: torch.Tensor, n: int, method: str = "sort",
                  nms_radius: float | None = None, seed: int = 0) -> torch.Tensor:
    """Unchecked core of :func:`select_keypoints` (finite inputs, an NMS method with its radius): no host read
    for ``"sort"`` and ``"prob"`` (the odometry's front-end takes it on the network's own outputs)."""
    candidates = torch.arange(points.shape[0], device=points.device)
    if method.startswith("nms"):
        candidates = local_minima(points, saliency, nms_radius)
    score = saliency[candidates]
    n = min(n, candidates.numel())
    if method.endswith("prob"):
        return candidates[_gumbel_top(score, n, seed)]
    return candidates[torch.argsort(score, stable=True)[:n]]
