"""select_keypoints: order, NMS against brute force, sampling law, boundary checks."""

from __future__ import annotations

import math

import pytest
import torch

from kdd_warp.models import keypoints
from kdd_warp.models.keypoints import select_keypoints


def cloud(device, n=400, seed=0):
    g = torch.Generator().manual_seed(seed)
    pts = torch.rand(n, 3, generator=g) * 4.0
    sal = torch.rand(n, generator=g)
    sal[10:20] = sal[5]  # ties
    return pts.to(device), sal.to(device)


def test_sort(device):
    pts, sal = cloud(device)
    idx = select_keypoints(pts, sal, 50)
    assert idx.dtype == torch.int64 and idx.device == pts.device and idx.numel() == 50
    assert torch.equal(idx.cpu(), torch.argsort(sal.cpu(), stable=True)[:50])
    assert select_keypoints(pts, sal, 1000).numel() == 400
    assert select_keypoints(pts, sal, 0).numel() == 0


@pytest.mark.parametrize("radius", [0.2, 0.6])
def test_nms_matches_brute_force(device, radius):
    pts, sal = cloud(device)
    idx = select_keypoints(pts, sal, 400, "nms", nms_radius=radius).cpu()
    p, s = pts.cpu().double(), sal.cpu()
    d = torch.cdist(p, p)
    rows = torch.arange(400)
    better = (s[None, :] < s[:, None]) | ((s[None, :] == s[:, None]) & (rows[None, :] < rows[:, None]))
    has_better = ((d <= radius) & better).any(1)
    expected = rows[~has_better]
    expected = expected[torch.argsort(s[expected], stable=True)]
    assert torch.equal(idx, expected)
    kept = p[idx]
    assert float((torch.cdist(kept, kept) + torch.eye(len(idx)) * 1e9).min()) > radius * (1 - 1e-5)
    dense = select_keypoints(pts, sal, 5, "nms", nms_radius=3.0)  # rows wider than the first pass
    assert dense.numel() >= 1 and int(dense[0]) == int(torch.argmin(sal))


def _brute_force_minima(pts: torch.Tensor, sal: torch.Tensor, radius: float) -> torch.Tensor:
    p, s = pts.cpu().double(), sal.cpu()
    rows = torch.arange(p.shape[0])
    better = (s[None, :] < s[:, None]) | ((s[None, :] == s[:, None]) & (rows[None, :] < rows[:, None]))
    return rows[~((torch.cdist(p, p) <= radius) & better).any(1)]


@pytest.mark.parametrize("radius", [1.5, 10.0])  # 10: every point within the radius of every other
def test_nms_memory_is_not_quadratic(device, monkeypatch, radius):
    """Dense neighbourhoods never build an ``N×N`` table: the first pass is ``N×32``, the wide pass chunked (a tiny
    chunk budget here, so chunks of one and of several rows both run); the minima equal brute force's."""
    n = 3000
    pts, sal = cloud(device, n=n, seed=3)
    tables = []

    def recording(queries, supports, radius, max_neighbors, *args, **kwargs):
        tables.append(queries.shape[0] * max_neighbors)
        return real(queries, supports, radius, max_neighbors, *args, **kwargs)

    real = keypoints.radius_search
    monkeypatch.setattr(keypoints, "radius_search", recording)
    monkeypatch.setattr(keypoints, "NMS_CHUNK_ENTRIES", 8192)
    minima = keypoints.local_minima(pts, sal, radius)
    assert torch.equal(minima.cpu(), _brute_force_minima(pts, sal, radius))
    assert len(tables) > 2 and max(tables) <= 32 * n, (len(tables), max(tables))


def test_prob_law_and_determinism(device):
    pts = torch.zeros(3, 3, device=device)
    sal = torch.tensor([0.0, math.log(2.0), math.log(4.0)], device=device)
    draws = torch.stack([select_keypoints(pts, sal, 1, "prob", seed=s)[0] for s in range(1500)]).cpu()
    freq = torch.bincount(draws, minlength=3).double() / 1500
    assert torch.allclose(freq, torch.tensor([4 / 7, 2 / 7, 1 / 7], dtype=torch.float64), atol=0.04)
    pts, sal = cloud(device)
    a = select_keypoints(pts, sal * 20, 30, "prob", seed=7)
    assert torch.equal(a, select_keypoints(pts, sal * 20, 30, "prob", seed=7))
    assert len(set(a.tolist())) == 30
    assert float(sal[a].mean()) < float(sal.mean())  # biased towards salient points
    b = select_keypoints(pts, sal, 30, "nms_prob", nms_radius=0.5, seed=1)
    allowed = set(select_keypoints(pts, sal, 400, "nms", nms_radius=0.5).tolist())
    assert set(b.tolist()) <= allowed and len(set(b.tolist())) == b.numel()


def test_errors_and_empty(device):
    pts, sal = cloud(device)
    with pytest.raises(ValueError, match="nms_radius"):
        select_keypoints(pts, sal, 5, "nms")
    with pytest.raises(ValueError, match="nms_radius"):
        select_keypoints(pts, sal, 5, "nms", nms_radius=-1.0)
    with pytest.raises(ValueError, match="method"):
        select_keypoints(pts, sal, 5, "random")
    with pytest.raises(ValueError, match="saliency"):
        select_keypoints(pts, sal[1:], 5)
    bad = sal.clone()
    bad[0] = float("inf")
    with pytest.raises(ValueError, match="saliency"):
        select_keypoints(pts, bad, 5)
    with pytest.raises(ValueError, match="n must"):
        select_keypoints(pts, sal, -1)
    for bad in (5.0, True, "5"):
        with pytest.raises(TypeError, match="n must be an int"):
            select_keypoints(pts, sal, bad)
    with pytest.raises(TypeError, match="saliency"):
        select_keypoints(pts, sal.long(), 5)
    empty = torch.zeros(0, 3, device=device)
    for method in ("sort", "prob", "nms", "nms_prob"):
        assert select_keypoints(empty, torch.zeros(0, device=device), 5, method, nms_radius=1.0).numel() == 0
