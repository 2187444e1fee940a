"""NearestIndex (cell grids + per-query cache) against a float64 brute-force nearest neighbour within a radius."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from clouds import clustered, lidar_scan, uniform, with_duplicates

from kdd_warp.se3 import se3_exp
from kdd_warp.structures.nearest import NearestIndex


def brute_nearest(queries: np.ndarray, points: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Float32-rounded coordinates, float64 distances: the nearest row within ``radius`` (lowest row on ties) or
    -1, and the squared distance to every point (for tolerance checks)."""
    q = queries.astype(np.float32).astype(np.float64)
    p = points.astype(np.float32).astype(np.float64)
    if len(p) == 0:
        return np.full(len(q), -1), np.zeros((len(q), 0))
    d2 = ((q[:, None] - p[None]) ** 2).sum(-1)
    nearest = d2.argmin(1)  # first minimum: the lower row
    return np.where(d2[np.arange(len(q)), nearest] <= radius**2, nearest, -1), d2


def assert_matches(index, d2_out, queries, points, radius):
    expected, d2 = brute_nearest(queries, points, radius)
    index, d2_out = index.cpu().numpy(), d2_out.cpu().numpy()
    rows = np.arange(len(queries))
    # a disagreement is only allowed where float32 rounding decides: an equally near point, or one at the radius
    if len(points):
        near = d2.min(1)
        found = index >= 0
        np.testing.assert_allclose(d2[rows[found], index[found]], near[found], rtol=1e-5, atol=1e-9)
        np.testing.assert_allclose(d2_out[found], near[found], rtol=1e-5, atol=1e-9)
        at_radius = np.abs(np.sqrt(near) - radius) <= 1e-5 * radius
        assert ((found == (expected >= 0)) | at_radius).all()
        ties = np.isclose(d2[rows, np.maximum(index, 0)], d2[rows, np.maximum(expected, 0)], rtol=1e-6, atol=0)
        assert ((index == expected) | ties | at_radius).all()
    else:
        assert (index == -1).all()


CLOUDS = {
    "uniform": lambda: uniform(3000, 1),
    "clustered": lambda: clustered(3000, 2, spread=0.05),
    "duplicates": lambda: with_duplicates(3000, 3),
    "negative_far": lambda: uniform(3000, 4, extent=20.0, offset=-1000.0),
    "lidar": lambda: lidar_scan(5, columns=400)[::3],
    "empty": lambda: np.zeros((0, 3)),
}


@pytest.mark.parametrize("cloud", list(CLOUDS))
@pytest.mark.parametrize("radius", [0.3, 1.5])
def test_cold_queries_match_brute_force(device, cloud, radius):
    points = CLOUDS[cloud]().astype(np.float64)
    rng = np.random.default_rng(7)
    centre = points.mean(0) if len(points) else np.zeros(3)
    spread = points.std(0) + 1.0 if len(points) else np.ones(3)
    queries = np.concatenate([centre + rng.normal(0, 1, (400, 3)) * spread,  # inside and around the cloud
                              points[rng.integers(0, len(points), 100)] if len(points) else np.zeros((100, 3)),
                              centre[None] + 1e4])  # exact hits, far away
    index = NearestIndex(torch.tensor(points, device=device), radius)
    idx, d2 = index.query(torch.tensor(queries, device=device))
    assert idx.dtype == torch.int64 and idx.shape == (len(queries),) and idx.device.type == device.split(":")[0]
    assert_matches(idx, d2, queries, points, radius)


@pytest.mark.parametrize("motion", ["converging", "large_steps", "random_jumps"])
def test_cached_queries_match_brute_force_every_step(device, motion):
    """A cache carried across calls (ICP's use) never changes an answer, however far the queries move."""
    points = lidar_scan(6, columns=500)[::2].astype(np.float64)
    rng = np.random.default_rng(8)
    base = points[rng.integers(0, len(points), 1500)] + rng.normal(0, 0.2, (1500, 3))
    radius = 1.0
    index = NearestIndex(torch.tensor(points, device=device), radius)
    cache = index.cache(len(base), torch.device(device))
    for step in range(8):
        if motion == "converging":  # a transform shrinking towards identity, like Gauss-Newton iterates
            xi = np.array([0.3, -0.2, 0.05, 0.01, -0.02, 0.03]) * 0.4**step
        elif motion == "large_steps":
            xi = rng.normal(0, 0.5, 6) * np.array([1, 1, 1, 0.1, 0.1, 0.1])
        else:
            xi = np.zeros(6)
        T = se3_exp(xi)
        queries = base @ T[:3, :3].T + T[:3, 3]
        if motion == "random_jumps":
            queries = queries.copy()
            queries[rng.random(len(queries)) < 0.3] += rng.normal(0, 2.0, 3)
        idx, d2 = index.query(torch.tensor(queries, device=device), cache)
        assert_matches(idx, d2, queries, points, radius)


def test_cache_skips_searches_that_cannot_change(device):
    """Queries that did not move keep their answers unsearched: the cached bound proves them (every entry's anchor
    stays where the first search left it)."""
    points = uniform(2000, 9)
    queries = torch.tensor(uniform(500, 10), device=device)
    index = NearestIndex(torch.tensor(points, device=device), 1.0)
    cache = index.cache(500, torch.device(device))
    first = index.query(queries, cache)[0]
    anchors = cache._tensors[1].clone()
    again = index.query(queries + 1e-4, cache)[0]  # a tiny move: provably the same answers for most
    assert torch.equal(first, again) or (first != again).float().mean() < 0.01
    assert (cache._tensors[1] == anchors).all(1).float().mean() > 0.9
