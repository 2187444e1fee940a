"""radius_neighbors and knn against float64 brute force / cKDTree."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from clouds import clustered, lidar_scan, uniform, with_duplicates
from hypothesis import given, settings
from hypothesis import strategies as st
from neighbor_reference import assert_neighbors_match, knn_reference, radius_reference
from scipy.spatial import cKDTree

from kdd_warp import knn, radius_neighbors

CLOUDS = {
    "uniform": lambda: (uniform(3000, 1, extent=6.0), 0.5),
    "clustered": lambda: (clustered(3000, 2, spread=0.3), 0.25),
    "duplicates": lambda: (with_duplicates(2000, 3), 0.4),
    "negative": lambda: (uniform(2000, 4, extent=5.0, offset=-1000.0), 0.5),
    "lidar_km": lambda: (lidar_scan(5, beams=16, columns=500, origin=(-812.0, 1000.0, -3.0)), 0.6),
    "indoor_cm": lambda: (uniform(3000, 6, extent=0.3), 0.01),
}


def _band_counts(q, s, radius, tol):
    """Supports within ``tol`` of the radius: the slack a float32 count may have."""
    tree = cKDTree(np.asarray(s, np.float64))
    hi = tree.query_ball_point(q.astype(np.float64), radius + tol, return_length=True)
    lo = tree.query_ball_point(q.astype(np.float64), max(radius - tol, 0.0), return_length=True)
    return hi - lo


@pytest.mark.parametrize("name", CLOUDS)
def test_radius_matches_brute_force(name, device):
    pts, radius = CLOUDS[name]()
    supports = pts
    queries = pts[::3] + np.float32(0.1 * radius)
    h = 16
    result = radius_neighbors(
        torch.from_numpy(queries).to(device), torch.from_numpy(supports).to(device), radius, h, return_counts=True
    )
    idx, counts = result.indices, result.counts
    assert idx.device.type == device and idx.dtype == torch.int64
    ref_idx, ref_dist, ref_counts = radius_reference(queries, supports, radius, h)
    assert_neighbors_match(idx.cpu().numpy(), ref_idx, ref_dist, queries, supports, radius)
    slack = _band_counts(queries, supports, radius, 1e-6 * radius + 1e-7 * (1 + np.abs(pts).max()))
    assert (np.abs(counts.cpu().numpy() - ref_counts) <= slack).all()


@pytest.mark.parametrize("name", CLOUDS)
def test_knn_matches_brute_force(name, device):
    pts, _ = CLOUDS[name]()
    pts = pts[:1500]
    queries = pts[::5] + np.float32(0.01)
    result = knn(torch.from_numpy(queries).to(device), torch.from_numpy(pts).to(device), 12)
    idx, dist = result.indices, result.distances
    assert dist.dtype == torch.float32 and dist.device.type == device
    ref_idx, ref_dist = knn_reference(queries, pts, 12)
    assert_neighbors_match(idx.cpu().numpy(), ref_idx, ref_dist, queries, pts)
    np.testing.assert_allclose(dist.cpu().numpy(), ref_dist, rtol=1e-5, atol=1e-5 * (1 + np.abs(pts).max()))


def test_self_query_matches_separate_query(device):
    pts = torch.from_numpy(clustered(4000, 7)).to(device)
    same = radius_neighbors(pts, pts, 0.3, 20)
    separate = radius_neighbors(pts, pts.clone(), 0.3, 20)
    assert torch.equal(same, separate)


def test_exact_arithmetic_ties_and_boundary(device):
    """Dyadic coordinates make float32 exact: ties go to the lower index, the radius is inclusive."""
    rng = np.random.default_rng(0)
    pts = (rng.integers(-6, 6, (1500, 3)) * 0.25).astype(np.float32)
    t = torch.from_numpy(pts).to(device)
    idx, counts = radius_neighbors(t, t, 0.5, 40, return_counts=True)
    ref_idx, _, ref_counts = radius_reference(pts, pts, 0.5, 40)
    np.testing.assert_array_equal(idx.cpu().numpy(), ref_idx)
    np.testing.assert_array_equal(counts.cpu().numpy(), ref_counts)
    kidx, kdist = knn(t, t, 30)
    ref_kidx, ref_kdist = knn_reference(pts, pts, 30)
    np.testing.assert_array_equal(kidx.cpu().numpy(), ref_kidx)
    np.testing.assert_allclose(kdist.cpu().numpy(), ref_kdist, rtol=1e-6)


def test_batches_only_see_their_own_cloud(device):
    a, b = uniform(800, 10, extent=3.0), uniform(600, 11, extent=3.0)  # the same region of space
    pts = np.concatenate([a, b])
    lengths = torch.tensor([800, 600], device=device)
    t = torch.from_numpy(pts).to(device)
    idx = radius_neighbors(t, t, 0.4, 24, lengths, lengths)
    ref_idx, ref_dist, _ = radius_reference(pts, pts, 0.4, 24, [800, 600], [800, 600])
    assert_neighbors_match(idx.cpu().numpy(), ref_idx, ref_dist, pts, pts, 0.4)
    kidx, _ = knn(t, t, 8, lengths, lengths)
    ref_kidx, ref_kdist = knn_reference(pts, pts, 8, [800, 600], [800, 600])
    assert_neighbors_match(kidx.cpu().numpy(), ref_kidx, ref_kdist, pts, pts)
    got = kidx.cpu().numpy()
    assert (got[:800] < 800).all() and ((got[800:] >= 800) & (got[800:] < 1400)).all()


def test_knn_sparse_outliers_need_growing_radius(device):
    """A dense blob plus far outliers: the outliers' neighbours lie far beyond the pilot radius."""
    blob = clustered(2000, 12, clusters=1, spread=0.05)
    outliers = uniform(20, 13, extent=400.0)
    pts = np.concatenate([blob, outliers])
    idx, dist = knn(torch.from_numpy(pts).to(device), torch.from_numpy(pts).to(device), 6)
    ref_idx, ref_dist = knn_reference(pts, pts, 6)
    assert_neighbors_match(idx.cpu().numpy(), ref_idx, ref_dist, pts, pts)


@pytest.mark.parametrize("k", [5, 140])  # a thread-local heap and one in the rows
def test_knn_queries_far_outside_the_supports(device, k):
    """Queries hundreds of metres outside a small cloud of supports: each grows its radius past its own reach (its
    distance from the support box) and ends with the exact nearest, however far."""
    supports = clustered(400, 21, clusters=3, spread=0.2)
    queries = np.concatenate([uniform(30, 22, extent=600.0) + 300.0, supports[:10] + 0.01])
    idx, dist = knn(torch.from_numpy(queries).to(device), torch.from_numpy(supports).to(device), k)
    ref_idx, ref_dist = knn_reference(queries, supports, k)
    assert_neighbors_match(idx.cpu().numpy(), ref_idx, ref_dist, queries, supports)
    np.testing.assert_allclose(dist.cpu().numpy(), ref_dist, rtol=1e-5, atol=1e-4)


def test_growth_cells_reach_the_cloud():
    """kNN's coarser grids: 2r, 4r, 8r, then 8x coarser until one spans the diagonal (an isolated query's far shells
    scan few cells), never more than the kernels hold."""
    from kdd_warp.kernels import hashgrid

    from kdd_warp.ops.neighbors import growth_cells

    assert growth_cells(0.5, 2.0) == [1.0, 2.0, 4.0]
    cells = growth_cells(0.1, 300.0)
    assert cells[:3] == [0.2, 0.4, 0.8] and cells[-1] >= 300.0 > cells[-2]
    assert all(b == 8.0 * a for a, b in zip(cells[2:], cells[3:], strict=False))
    assert len(growth_cells(1e-6, 1e9)) == hashgrid.MAX_LEVELS


def test_knn_pads_small_clouds(device):
    pts = torch.tensor([[0.0, 0, 0], [1, 0, 0], [5, 5, 5], [5, 5, 6], [5, 5, 8]], device=device)
    lengths = torch.tensor([2, 3], device=device)
    idx, dist = knn(pts, pts, 3, lengths, lengths)
    assert idx[:2, 2].tolist() == [5, 5] and math.isinf(dist[0, 2].item())
    assert idx[0, :2].tolist() == [0, 1] and idx[4].tolist() == [4, 3, 2]
    np.testing.assert_allclose(dist[4].cpu().numpy(), [0.0, 2.0, 3.0])


def test_empty_inputs(device):
    empty = torch.zeros((0, 3), device=device)
    pts = torch.from_numpy(uniform(10, 0)).to(device)
    assert radius_neighbors(empty, pts, 1.0, 4).shape == (0, 4)
    idx, counts = radius_neighbors(pts, empty, 1.0, 4, return_counts=True)
    assert (idx == 0).all() and (counts == 0).all()
    kidx, kdist = knn(pts, empty, 3)
    assert (kidx == 0).all() and torch.isinf(kdist).all()
    lengths = torch.tensor([0, 10], device=device)
    idx = radius_neighbors(pts, pts, 100.0, 4, torch.tensor([10, 0], device=device), lengths)
    assert (idx == 10).all()


def test_float64_input_returns_float64_distances(device):
    pts = torch.from_numpy(uniform(200, 3)).double().to(device)
    idx, dist = knn(pts, pts, 4)
    assert dist.dtype == torch.float64 and (dist[:, 0] == 0).all()


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"queries": torch.zeros(5, 2)}, ValueError, "queries"),
        ({"supports": torch.zeros(5, 3, dtype=torch.int32)}, TypeError, "supports"),
        ({"supports": torch.tensor([[0.0, float("nan"), 0]])}, ValueError, "NaN"),
        ({"queries": torch.tensor([[0.0, float("inf"), 0]])}, ValueError, "queries"),
        ({"radius": 0.0}, ValueError, "radius"),
        ({"radius": -1.0}, ValueError, "radius"),
        ({"radius": float("nan")}, ValueError, "radius"),
        ({"radius": float("inf")}, ValueError, "radius"),
        ({"max_neighbors": 0}, ValueError, "max_neighbors"),
        ({"max_neighbors": 2.5}, TypeError, "max_neighbors"),
        ({"query_lengths": torch.tensor([2, 2])}, ValueError, "query_lengths"),
        ({"support_lengths": torch.tensor([1.0, 3.0])}, TypeError, "support_lengths"),
        ({"query_lengths": torch.tensor([4]), "support_lengths": torch.tensor([2, 2])}, ValueError, "clouds"),
        ({"queries": np.zeros((4, 3))}, TypeError, "queries"),
    ],
)
def test_radius_rejects_bad_input(kwargs, error, match):
    args = {"queries": torch.zeros(4, 3), "supports": torch.zeros(4, 3), "radius": 1.0, "max_neighbors": 4}
    args.update(kwargs)
    with pytest.raises(error, match=match):
        radius_neighbors(**args)


@pytest.mark.parametrize("k", [0, -3])
def test_knn_rejects_bad_k(k):
    with pytest.raises(ValueError, match="k"):
        knn(torch.zeros(4, 3), torch.zeros(4, 3), k)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_mixed_devices_rejected():
    with pytest.raises(ValueError, match="device|cuda|cpu"):
        radius_neighbors(torch.zeros(4, 3), torch.zeros(4, 3, device="cuda"), 1.0, 4)


@settings(max_examples=25, deadline=None)
@given(
    sizes=st.lists(st.integers(0, 40), min_size=1, max_size=4),
    h=st.integers(1, 12),
    radius=st.floats(0.05, 2.0),
    seed=st.integers(0, 2**16),
)
def test_properties_shapes_padding_sorting_isolation(sizes, h, radius, seed):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-1, 1, (sum(sizes), 3)).astype(np.float32)
    t = torch.from_numpy(pts)
    lengths = torch.tensor(sizes)
    idx, counts = radius_neighbors(t, t, radius, h, lengths, lengths, return_counts=True)
    n = len(pts)
    assert idx.shape == (n, h)
    start = 0
    for ln in sizes:
        rows = idx[start : start + ln]
        valid = rows < n
        # padding only after the real neighbours, exactly min(count, h) of them
        assert torch.equal(valid.sum(1), counts[start : start + ln].clamp(max=h))
        assert (valid[:, :-1] | ~valid[:, 1:]).all()
        assert ((rows[valid] >= start) & (rows[valid] < start + ln)).all()
        d = torch.where(valid, (t[rows.clamp(max=n - 1)] - t[start : start + ln, None]).norm(dim=2), torch.inf)
        assert (d[valid] <= radius * (1 + 1e-6)).all()
        assert (d[:, 1:] >= d[:, :-1] - 1e-6).all()
        start += ln


def test_rows_of_a_cloud_without_supports_are_padded_and_bounds_are_checked(device):
    """A batch where one cloud has queries but no supports: its rows are padding, the other cloud's rows are its
    brute-force neighbours; NaN supports are refused even when there is no query, as are NaN self-queries."""
    pts = torch.from_numpy(uniform(30, 4)).to(device)
    q_len, s_len = torch.tensor([20, 10], device=device), torch.tensor([30, 0], device=device)
    idx, counts = radius_neighbors(pts, pts, 0.8, 5, q_len, s_len, return_counts=True)
    kidx, kdist = knn(pts, pts, 3, q_len, s_len)
    assert (idx[20:] == 30).all() and (counts[20:] == 0).all()
    assert (kidx[20:] == 30).all() and torch.isinf(kdist[20:]).all()
    d = torch.cdist(pts[:20].double(), pts.double())
    np.testing.assert_array_equal(kidx[:20].cpu().numpy(), d.argsort(dim=1, stable=True)[:, :3].cpu().numpy())
    assert torch.equal(counts[:20].cpu(), (d <= 0.8).sum(1).cpu())
    bad = pts.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="supports contains NaN"):
        radius_neighbors(pts[:0], bad, 0.8, 5)
    with pytest.raises(ValueError, match="queries contains NaN"):
        knn(bad, bad, 3)


@pytest.mark.parametrize("op", ["radius", "radius_exact", "knn"])
def test_heaps_in_the_thread_in_the_rows_and_sorted_after_agree(device, monkeypatch, op):
    """The three ways a row gets its heap and its order give the same rows, on ties (a dyadic grid), sparse
    outliers (kNN retries), batches and chunked sorts: the thread-local heap (rows of at most
    ``max(LOCAL_CAPACITIES)``), the heap in the output row sorted in the kernel, and that heap sorted afterwards by
    packed (distance, index) keys (CUDA's way for wide rows)."""
    from kdd_warp.kernels import hashgrid

    from kdd_warp.ops import neighbors as nb

    grid = np.stack(np.meshgrid(*[np.arange(6) * 0.25] * 3, indexing="ij"), -1).reshape(-1, 3)
    pts = torch.from_numpy(np.concatenate([grid, uniform(300, 8) * 3.0, [[40.0, 40, 40], [-40.0, 0, 0]]])).float()
    pts = pts.to(device)
    lengths = torch.tensor([216, 302], device=device)

    def run():
        if op == "knn":
            return knn(pts, pts, 12, lengths, lengths)
        return radius_neighbors(pts, pts, 0.6, 16, lengths, lengths, return_counts=op == "radius_exact")

    local = run()
    monkeypatch.setattr(hashgrid, "LOCAL_CAPACITIES", ())
    monkeypatch.setattr(nb, "KERNEL_SORT_DEVICES", ("cpu", "cuda"))
    in_kernel = run()
    monkeypatch.setattr(nb, "KERNEL_SORT_DEVICES", ())
    monkeypatch.setattr(nb, "SORT_CHUNK_ENTRIES", 16 * 37)  # several sort chunks, a ragged last one
    after = run()
    for other in (in_kernel, after):
        for a, b in zip(local if op != "radius" else [local], other if op != "radius" else [other], strict=True):
            assert torch.equal(a, b)


def test_every_local_capacity_matches_brute_force(device):
    """Each thread-local heap capacity, at a width that just fits it (the heap full, sift-downs at every depth), and
    a row wider than any: the nearest ``H`` within the radius of a brute-force float64 search."""
    from kdd_warp.kernels import hashgrid

    pts = uniform(900, 12, extent=2.0)
    t = torch.from_numpy(pts).to(device)
    for width in (*hashgrid.LOCAL_CAPACITIES, 150):
        idx = radius_neighbors(t, t, 1.5, width)
        ref_idx, ref_dist, _ = radius_reference(pts, pts, 1.5, width)
        assert_neighbors_match(idx.cpu().numpy(), ref_idx, ref_dist, pts, pts, radius=1.5)


def test_support_bounds_read_once_equal_the_searchs_own(device):
    """:func:`support_bounds` of several stacks (an empty cloud among them) in one read: each box the search would
    read itself, at 5e6 m, and a search given them returns the same table; NaN supports are refused."""
    from kdd_warp import _frame
    from kdd_warp.ops.neighbors import radius_search, support_bounds

    rng = np.random.default_rng(8)
    pts = torch.as_tensor(rng.uniform(-5, 5, (120, 3)) + 5e6, device=device)
    lengths = [50, 0, 70]
    coarse = pts[::4].contiguous()
    boxes = support_bounds([(pts, lengths), (coarse, [30])])
    assert boxes[0][1] is None and len(boxes[1]) == 1
    assert boxes[0][0] == _frame.bounds(pts[:50], "p") and boxes[0][2] == _frame.bounds(pts[50:], "p")
    assert boxes[1][0] == _frame.bounds(coarse, "p")
    own = radius_search(pts, pts, 1.5, 16, lengths, lengths)
    given_boxes = radius_search(pts, pts, 1.5, 16, lengths, lengths, bounds=boxes[0])
    assert torch.equal(own.indices, given_boxes.indices) and torch.equal(own.counts, given_boxes.counts)
    bad = pts.clone()
    bad[60, 1] = math.nan
    with pytest.raises(ValueError, match="NaN"):
        support_bounds([(bad, lengths)])


def test_grid_cache_keeps_the_recently_used_shapes(device, monkeypatch):
    """Searches at shapes the cache holds make no hash grid anew (a TCKDD pyramid's 10 shapes a sweep, every sweep,
    while the cache held 8 first in first out), it evicts the least recently used shape first, and the answers do
    not depend on which grid object served them."""
    import warp as wp

    from kdd_warp.ops import neighbors

    rng = np.random.default_rng(3)
    cloud = torch.tensor(rng.uniform(-20, 20, (20000, 3)) * [1.0, 1.0, 0.1], dtype=torch.float32, device=device)
    n = [cloud.shape[0]]
    extent = (cloud.max(0).values - cloud.min(0).values).tolist()
    shapes = {}
    for r in (0.3, 0.6, 1.2, 2.4, 4.8, 9.6):  # one radius per grid shape
        shapes.setdefault(tuple(neighbors._grid_dims(extent, n[0], r)), r)
    radii = list(shapes.values())
    assert len(radii) >= 4
    made = []
    build = wp.HashGrid.__init__
    monkeypatch.setattr(wp.HashGrid, "__init__", lambda self, *a, **k: (made.append(a), build(self, *a, **k))[1])
    monkeypatch.setattr(neighbors, "_GRIDS", {})
    first = [neighbors.radius_search(cloud, cloud, r, 8, n, n).indices for r in radii]
    assert made == list(shapes)  # one grid a shape
    again = [neighbors.radius_search(cloud, cloud, r, 8, n, n).indices for r in radii]
    assert len(made) == len(radii)  # every shape reused
    for a, b in zip(first, again, strict=True):
        assert torch.equal(a, b)
    monkeypatch.setattr(neighbors, "GRID_CACHE_SIZE", 3)
    monkeypatch.setattr(neighbors, "_GRIDS", {})
    made.clear()
    a, b, c, d = radii[:4]
    for r in (a, b, c, a, d, a, b):
        neighbors.radius_search(cloud, cloud, r, 8, n, n)
    # a stays (used again before d came); b was the least recent when d came: made anew at the end
    assert made == [tuple(neighbors._grid_dims(extent, n[0], r)) for r in (a, b, c, d, b)]
    assert len(neighbors._GRIDS) == 3
