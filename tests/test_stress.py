"""Sizes that only a GPU meets in practice, checked against float64 references: a voxel map grown from its default
table past a million voxels (in one insert and in many), a million points through neighbour search, subsampling
and normals, 100 k × 100 k descriptor matching, all 5e6 m from the origin where coordinates enter. The map tests
also run on the CPU; the others skip there (the unit tests cover the same code at CPU sizes)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from clouds import slab
from neighbor_reference import assert_neighbors_match, radius_reference, subsample_reference
from scipy.spatial import cKDTree

from kdd_warp import estimate_normals, grid_subsample, knn, match_descriptors, radius_neighbors
from kdd_warp.structures.voxel_map import VoxelHashMap

pytestmark = pytest.mark.slow
OFFSET = np.array([5e6, -4.5e6, 5e4])  # UTM-like, whole metres: voxel boundaries stay where they are
MILLION = 1 << 20
SAMPLE = 2000  # rows checked against the references


def gpu_only(device: str) -> None:
    if device == "cpu":
        pytest.skip("a GPU stress size (the unit tests cover this op on the CPU)")


def lattice(n: int, seed: int) -> np.ndarray:
    """``n`` points, one in each of ``n`` distinct 1 m voxels of a 128 × 128 × 64 block, in random order."""
    rng = np.random.default_rng(seed)
    cells = rng.permutation(128 * 128 * 64)[:n]
    ijk = np.stack(np.unravel_index(cells, (128, 128, 64)), 1).astype(np.float64)
    return ijk + rng.uniform(0.1, 0.9, ijk.shape) - np.array([64.0, 64.0, 32.0])


def check_map_holds(m: VoxelHashMap, points: np.ndarray, device: str) -> None:
    """Every point is stored once and found at distance 0 by its own query."""
    assert m.num_voxels == len(points) and m.num_points == len(points)
    assert m.capacity >= len(points) / 0.75
    rows = np.random.default_rng(0).choice(len(points), 50_000, replace=False)
    found = m.nearest(torch.from_numpy(points[rows] + OFFSET).to(device))
    np.testing.assert_allclose(found.point.cpu().numpy() - OFFSET, points[rows], atol=1e-4)
    assert float(found.distance.max()) < 1e-4


def test_map_grows_past_a_million_voxels_in_one_insert(device):
    points = lattice(MILLION, 1)
    m = VoxelHashMap(voxel_size=1.0, max_points_per_voxel=1, max_range=500.0, device=device)
    start = m.capacity
    m.insert(torch.from_numpy(points + OFFSET).to(device))  # an empty map takes its origin from the points
    assert m.capacity >= 256 * start
    check_map_holds(m, points, device)


def test_map_grows_past_a_million_voxels_in_many_inserts(device):
    points = lattice(MILLION, 2)
    m = VoxelHashMap(voxel_size=1.0, max_points_per_voxel=1, max_range=500.0, device=device)
    m.recenter(OFFSET)
    capacities = set()
    for chunk in np.array_split(points, 64):
        m.insert(torch.from_numpy(chunk + OFFSET).to(device))
        capacities.add(m.capacity)
    assert len(capacities) >= 5  # it grew step by step (16 k points a step)
    check_map_holds(m, points, device)


def test_map_refuses_growth_past_the_memory_limit(device, monkeypatch):
    """A table that would pass the memory limit raises a clear error instead of allocating (or spinning)."""
    from kdd_warp import _checks

    monkeypatch.setattr(_checks, "MEMORY_LIMIT", 1 << 20)
    m = VoxelHashMap(voxel_size=1.0, max_points_per_voxel=1, max_range=500.0, device=device)
    with pytest.raises(ValueError, match="over the limit"):
        m.insert(torch.from_numpy(lattice(100_000, 3)).to(device))


def sample_rows(n: int) -> np.ndarray:
    return np.sort(np.random.default_rng(1).choice(n, SAMPLE, replace=False))


def test_million_point_search(device):
    gpu_only(device)
    cloud = slab(MILLION, 4).astype(np.float64)
    p = torch.from_numpy(cloud + OFFSET).to(device)
    rows = sample_rows(len(cloud))
    idx = radius_neighbors(p, p, 0.6, 32).cpu().numpy()[rows]
    ref_idx, ref_dist, _ = radius_reference(cloud[rows], cloud, 0.6, 32)
    assert_neighbors_match(idx, ref_idx, ref_dist, cloud[rows], cloud, radius=0.6)
    kidx, kdist = (t.cpu().numpy()[rows] for t in knn(p, p, 16))
    tree_dist, tree_idx = cKDTree(cloud).query(cloud[rows], 16)
    ref_idx, ref_dist = tree_idx.astype(np.int64), tree_dist
    assert_neighbors_match(kidx, ref_idx, ref_dist, cloud[rows], cloud)
    np.testing.assert_allclose(kdist, ref_dist, atol=1e-5)


def test_million_point_subsampling(device):
    gpu_only(device)
    cloud = slab(MILLION, 5).astype(np.float64) + OFFSET
    sub, lengths, inverse = (t.cpu().numpy() for t in grid_subsample(torch.from_numpy(cloud).to(device), 0.3))
    ref_inverse, _, ref_lengths = subsample_reference(cloud, 0.3)
    np.testing.assert_array_equal(inverse, ref_inverse)
    np.testing.assert_array_equal(lengths, ref_lengths)
    counts = np.bincount(ref_inverse)
    mean = np.stack([np.bincount(ref_inverse, cloud[:, i] - OFFSET[i]) for i in range(3)], 1) / counts[:, None]
    np.testing.assert_allclose(sub - OFFSET, mean, atol=1e-5)


def test_million_point_normals(device):
    gpu_only(device)
    rng = np.random.default_rng(6)
    xy = rng.uniform(-50, 50, (MILLION, 2))
    cloud = np.column_stack([xy, 0.05 * np.sin(xy[:, 0] / 7) + 0.1 * xy[:, 1] / 50])  # a smooth sheet
    normals = estimate_normals(torch.from_numpy(cloud + OFFSET).to(device), k=16, viewpoint=OFFSET + [0, 0, 10])
    rows = sample_rows(len(cloud))
    dist, nb = cKDTree(cloud).query(cloud[rows], 17)
    clear = dist[:, 16] - dist[:, 15] > 1e-5  # rows whose 16 nearest float32 rounding cannot change
    nb = nb[clear, :16]
    local = cloud[nb] - cloud[nb].mean(1, keepdims=True)
    ref = np.linalg.eigh(np.einsum("rki,rkj->rij", local, local))[1][:, :, 0]
    ref *= np.sign(ref[:, 2:3])  # towards the viewpoint above the sheet
    assert clear.mean() > 0.95
    np.testing.assert_allclose(normals.normals.cpu().numpy()[rows][clear], ref, atol=1e-6)


def nearest_two(a: torch.Tensor, b: torch.Tensor, chunk: int = 2048):
    """float64 references without a full distance matrix: per row of ``a`` the nearest column of ``b`` and the two
    smallest distances; per column of ``b`` the nearest row and the two smallest distances."""
    row_best, row_index, col_best, col_index = [], [], None, None
    for i in range(0, len(a), chunk):
        d = torch.cdist(a[i : i + chunk], b)
        top = d.topk(2, dim=1, largest=False)
        row_best.append(top.values)
        row_index.append(top.indices[:, 0])
        top = d.topk(2, dim=0, largest=False)
        values, indices = top.values, top.indices + i
        if col_best is not None:  # merge with the running two best of every column
            values, order = torch.cat([col_best, values]).topk(2, dim=0, largest=False)
            indices = torch.cat([col_index, indices]).gather(0, order)
        col_best, col_index = values, indices
    return torch.cat(row_best), torch.cat(row_index), col_best.T, col_index[0]


def test_matching_100k_by_100k(device):
    gpu_only(device)
    g = torch.Generator().manual_seed(7)
    a, b = torch.randn(100_000, 32, generator=g), torch.randn(100_000, 32, generator=g)
    pairs = match_descriptors(a.to(device), b.to(device)).cpu().numpy()
    row_best, nearest_b, col_best, nearest_a = (t.cpu().numpy() for t in nearest_two(a.double().to(device),
                                                                                        b.double().to(device)))
    ref = {(i, int(j)) for i, j in enumerate(nearest_b) if nearest_a[j] == i}
    got = {(int(i), int(j)) for i, j in pairs}
    tie = 1e-5 * float(row_best[:, 0].max())  # float32 expansion |a|² − 2a·b + |b|²: ambiguity near ties only
    for i, j in got ^ ref:
        assert row_best[i, 1] - row_best[i, 0] < tie or col_best[j, 1] - col_best[j, 0] < tie, (i, j)
    assert len(got ^ ref) <= len(ref) // 1000
    assert len(ref) > 1000
