"""match_descriptors against float64 brute force (scipy cdist)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.distance import cdist

from kdd_warp import match_descriptors
from kdd_warp.ops import matching


def _reference(a: np.ndarray, b: np.ndarray, mutual: bool, metric: str, max_distance=None) -> np.ndarray:
    if metric == "cosine":
        na = np.linalg.norm(a, axis=1, keepdims=True)
        nb = np.linalg.norm(b, axis=1, keepdims=True)
        d = 1.0 - (a / np.maximum(na, 1e-12)) @ (b / np.maximum(nb, 1e-12)).T
    else:
        d = cdist(a, b)
    fwd = d.argmin(1)  # first minimum: lowest index on ties
    back = d.argmin(0)
    keep = np.ones(len(a), bool)
    if mutual:
        keep &= back[fwd] == np.arange(len(a))
    if max_distance is not None:
        keep &= d[np.arange(len(a)), fwd] <= max_distance
    src = np.nonzero(keep)[0]
    return np.stack([src, fwd[src]], 1)


def _descriptors(n_src: int, n_tgt: int, dim: int, seed: int):
    rng = np.random.default_rng(seed)
    tgt = rng.random((n_tgt, dim)) * 100.0
    src = np.concatenate([tgt[rng.permutation(n_tgt)[: n_src // 2]] + rng.normal(0, 2.0, (n_src // 2, dim)),
                          rng.random((n_src - n_src // 2, dim)) * 100.0])
    return src, tgt


@pytest.mark.parametrize("metric", ["l2", "cosine"])
@pytest.mark.parametrize("mutual", [True, False])
def test_matches_brute_force_float64(device, metric, mutual):
    src, tgt = _descriptors(700, 900, 33, seed=1)
    out = match_descriptors(torch.from_numpy(src).to(device), torch.from_numpy(tgt).to(device), mutual, metric)
    assert out.dtype == torch.int64 and out.device.type == device and out.shape[1] == 2
    np.testing.assert_array_equal(out.cpu().numpy(), _reference(src, tgt, mutual, metric))


@pytest.mark.parametrize("metric", ["l2", "cosine"])
def test_mutual_pairs_and_nearest_pairs_match_brute_force(device, metric):
    """The unchecked cores the front-end and register() share: mutual pairs and both nearest-neighbour maps."""
    src, tgt = _descriptors(700, 900, 33, seed=4)
    a, b = torch.from_numpy(src).to(device), torch.from_numpy(tgt).to(device)
    np.testing.assert_array_equal(matching.mutual_pairs(a, b, metric).cpu().numpy(), _reference(src, tgt, True, metric))
    nearest = matching.nearest_pairs(a, b, metric)
    d = cdist(src, tgt) if metric == "l2" else None
    if d is not None:
        np.testing.assert_array_equal(nearest.target.cpu().numpy(), d.argmin(1))
        np.testing.assert_array_equal(nearest.source.cpu().numpy(), d.argmin(0))
        np.testing.assert_allclose(nearest.distance.cpu().numpy(), d.min(1), rtol=1e-9)


def test_tiles_give_the_same_answer(device, monkeypatch):
    src, tgt = _descriptors(500, 300, 16, seed=2)
    args = torch.from_numpy(src).to(device), torch.from_numpy(tgt).to(device)
    whole = match_descriptors(*args)
    monkeypatch.setattr(matching, "TILE_ELEMENTS", 7 * 300)  # 7 rows per tile, a ragged last tile
    np.testing.assert_array_equal(match_descriptors(*args).cpu().numpy(), whole.cpu().numpy())
    np.testing.assert_array_equal(whole.cpu().numpy(), _reference(src, tgt, True, "l2"))


def test_exact_ties_go_to_the_lowest_index(device, monkeypatch):
    """Small integers make every distance exact: duplicated rows tie, across tiles too."""
    rng = np.random.default_rng(3)
    tgt = rng.integers(0, 4, (200, 8)).astype(np.float64)  # many duplicated rows
    src = np.concatenate([tgt[::3], rng.integers(0, 4, (60, 8))]).astype(np.float64)
    monkeypatch.setattr(matching, "TILE_ELEMENTS", 13 * 200)
    for mutual in (True, False):
        out = match_descriptors(torch.from_numpy(src).to(device), torch.from_numpy(tgt).to(device), mutual)
        np.testing.assert_array_equal(out.cpu().numpy(), _reference(src, tgt, mutual, "l2"))


def test_max_distance(device):
    src, tgt = _descriptors(400, 400, 10, seed=4)
    for metric, limit in (("l2", 8.0), ("cosine", 0.01)):
        out = match_descriptors(torch.from_numpy(src).to(device), torch.from_numpy(tgt).to(device), True, metric,
                                max_distance=limit)
        ref = _reference(src, tgt, True, metric, limit)
        assert 0 < len(ref) < 400
        np.testing.assert_array_equal(out.cpu().numpy(), ref)


def test_float32_finds_a_nearest_neighbour(device):
    src, tgt = _descriptors(600, 800, 33, seed=5)
    src32, tgt32 = src.astype(np.float32), tgt.astype(np.float32)
    out = match_descriptors(torch.from_numpy(src32).to(device), torch.from_numpy(tgt32).to(device), mutual=False)
    d = cdist(src32.astype(np.float64), tgt32.astype(np.float64))
    chosen = d[out[:, 0].cpu().numpy(), out[:, 1].cpu().numpy()]
    np.testing.assert_allclose(chosen, d.min(1), rtol=1e-4, atol=1e-3)
    assert (out[:, 1].cpu().numpy() == d.argmin(1)).mean() > 0.99


def test_zero_rows_under_cosine(device):
    src = torch.zeros((3, 4), dtype=torch.float64, device=device)
    tgt = torch.eye(4, dtype=torch.float64, device=device)
    out = match_descriptors(src, tgt, mutual=False, metric="cosine")
    np.testing.assert_array_equal(out.cpu().numpy(), [[0, 0], [1, 0], [2, 0]])


def test_empty_inputs(device):
    some = torch.rand((5, 33), device=device)
    for a, b in ((some[:0], some), (some, some[:0])):
        out = match_descriptors(a, b)
        assert out.shape == (0, 2) and out.dtype == torch.int64 and out.device.type == device


def test_bad_input_raises(device):
    a = torch.rand((5, 33), device=device)
    with pytest.raises(ValueError, match="desc_tgt"):
        match_descriptors(a, torch.rand((5, 32), device=device))
    with pytest.raises(TypeError, match="desc_tgt"):
        match_descriptors(a, a.double())
    with pytest.raises(TypeError, match="desc_src"):
        match_descriptors(a.long(), a.long())
    with pytest.raises(ValueError, match="desc_src"):
        match_descriptors(a[0], a)
    bad = a.clone()
    bad[1, 2] = float("inf")
    with pytest.raises(ValueError, match="desc_src"):
        match_descriptors(bad, a)
    with pytest.raises(ValueError, match="metric"):
        match_descriptors(a, a, metric="l1")
    with pytest.raises(ValueError, match="max_distance"):
        match_descriptors(a, a, max_distance=-1.0)
    if device != "cpu":
        with pytest.raises(ValueError, match="desc_tgt"):
            match_descriptors(a, a.cpu())


def _assert_nearest_within(chosen: np.ndarray, scores: np.ndarray, tolerance: np.ndarray, agreement: float) -> None:
    """Each row's chosen column scores within ``tolerance`` (per row) of the row's exact minimum; at least the
    ``agreement`` fraction is the minimum itself."""
    rows = np.arange(len(chosen))
    excess = scores[rows, chosen] - scores.min(1)
    assert (excess <= tolerance).all(), f"worst excess {np.max(excess - tolerance)} over the tolerance"
    assert (chosen == scores.argmin(1)).mean() >= agreement


@pytest.mark.parametrize("metric", ["l2", "cosine"])
@pytest.mark.parametrize("offset", [0.0, 50.0])
def test_split_product_is_within_its_tolerance(device, metric, offset):
    """The float32 path of CUDA (plain float32 on the CPU, TF32 tensor cores on a GPU) against float64 brute force:
    both nearest maps within twice :func:`split_tolerance` of the exact minimum (FPFH-like offset descriptors too),
    over ragged tiles."""
    src, tgt = _descriptors(500, 700, 32, seed=6)
    src, tgt = src / 100.0 + offset, tgt / 100.0 + offset
    if metric == "cosine":
        src, tgt = (x / np.linalg.norm(x, axis=1, keepdims=True) for x in (src, tgt))
    a32, b32 = src.astype(np.float32), tgt.astype(np.float32)
    got = matching.nearest_pairs_split(torch.from_numpy(a32).to(device), torch.from_numpy(b32).to(device),
                                       metric == "l2", 9 * 700)
    a, b = a32.astype(np.float64), b32.astype(np.float64)
    scores = cdist(a, b) ** 2 if metric == "l2" else -(a @ b.T)
    a_norm2, b_norm2 = (a**2).sum(1), (b**2).sum(1)
    tol = matching.split_tolerance(32)
    agreement = 0.99 if offset == 0.0 else 0.0  # offset unit rows are near-ties everywhere: only the bound holds
    _assert_nearest_within(got.target.cpu().numpy(), scores, 2 * tol * (a_norm2 + b_norm2.max()), agreement)
    _assert_nearest_within(got.source.cpu().numpy(), scores.T, 2 * tol * (b_norm2 + a_norm2.max()), agreement)


def test_split_product_breaks_exact_ties_by_lowest_index(device):
    """Small integers are exact in the split product: duplicated rows tie, across tiles, as in float64."""
    rng = np.random.default_rng(7)
    tgt = rng.integers(0, 4, (200, 8)).astype(np.float32)
    src = np.concatenate([tgt[::3], rng.integers(0, 4, (60, 8))]).astype(np.float32)
    got = matching.nearest_pairs_split(torch.from_numpy(src).to(device), torch.from_numpy(tgt).to(device), True,
                                       13 * 200)
    d = cdist(src.astype(np.float64), tgt.astype(np.float64))
    np.testing.assert_array_equal(got.target.cpu().numpy(), d.argmin(1))
    np.testing.assert_array_equal(got.source.cpu().numpy(), d.argmin(0))
    np.testing.assert_allclose(got.distance.cpu().numpy(), d.min(1), rtol=1e-6)


def test_descriptors_that_require_grad(device):
    """Matching returns indices, with no gradient: descriptors from a network (requiring grad) match as detached."""
    g = torch.Generator().manual_seed(5)
    a, b = torch.randn(300, 16, generator=g), torch.randn(400, 16, generator=g)
    got = match_descriptors(a.to(device).requires_grad_(), b.to(device))
    assert torch.equal(got, match_descriptors(a.to(device), b.to(device)))
