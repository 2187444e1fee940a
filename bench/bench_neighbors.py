"""Neighbour search on a 120k-point 64-beam scan: kdd_warp vs scipy cKDTree vs Open3D (CPU).

Run: ``pytest bench/bench_neighbors.py --benchmark-only``. Radius 0.6 m / 32 neighbours, and kNN k=16; the
kdd_warp entries run on CUDA too where available (``bench/conftest.py``), normals on the same scan.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from clouds import lidar_scan
from scipy.spatial import cKDTree

from kdd_warp import estimate_normals, knn, radius_neighbors
from kdd_warp.ops import neighbors

RADIUS, MAX_NEIGHBORS, K = 0.6, 32, 16
ROUNDS = {"rounds": 5, "warmup_rounds": 1, "iterations": 1}


@pytest.fixture(scope="module")
def scan() -> np.ndarray:
    return lidar_scan(seed=0)


@pytest.fixture(scope="module")
def tree(scan):
    return cKDTree(scan)


@pytest.fixture(scope="module")
def o3d_index(scan):
    o3d = pytest.importorskip("open3d")
    return o3d, o3d.core.Tensor(scan)


@pytest.mark.benchmark(group="build 120k")
def test_build_kdd_warp(timed, device, scan):
    t = torch.from_numpy(scan).to(device)
    wscan = neighbors._warp.to_warp(t, neighbors.wp.vec3)
    grid = neighbors._grid(neighbors._warp.device_of(t), (t.max(0).values - t.min(0).values).tolist(), len(scan),
                           RADIUS)
    timed(grid.build, wscan, RADIUS)


@pytest.mark.benchmark(group="build 120k")
def test_build_ckdtree(benchmark, scan):
    benchmark.pedantic(cKDTree, args=(scan,), **ROUNDS)


@pytest.mark.benchmark(group="radius 0.6 m / 32, 120k (build + query)")
def test_radius_kdd_warp(timed, device, scan):
    t = torch.from_numpy(scan).to(device)
    timed(radius_neighbors, t, t, RADIUS, MAX_NEIGHBORS)


@pytest.mark.benchmark(group="radius 0.6 m / 32, 120k (build + query)")
@pytest.mark.parametrize("workers", [1, -1])
def test_radius_ckdtree(benchmark, scan, workers):
    def run():
        return cKDTree(scan).query(scan, k=MAX_NEIGHBORS, distance_upper_bound=RADIUS, workers=workers)

    benchmark.pedantic(run, **ROUNDS)


@pytest.mark.benchmark(group="radius 0.6 m / 32, 120k (build + query)")
def test_radius_open3d(benchmark, o3d_index):
    o3d, pts = o3d_index

    def run():
        nns = o3d.core.nns.NearestNeighborSearch(pts)
        nns.hybrid_index(RADIUS)
        return nns.hybrid_search(pts, RADIUS, MAX_NEIGHBORS)

    benchmark.pedantic(run, **ROUNDS)


@pytest.mark.benchmark(group="radius 0.6 m / 32, 120k (query only)")
def test_radius_query_kdd_warp(timed, device, scan):
    """The query kernel alone on a prebuilt grid (what the op does after its build)."""
    t = torch.from_numpy(scan).to(device)
    wdevice = neighbors._warp.device_of(t)
    wscan = neighbors._warp.to_warp(t, neighbors.wp.vec3)
    grid = neighbors._grid(wdevice, (t.max(0).values - t.min(0).values).tolist(), len(scan), RADIUS)
    grid.build(wscan, RADIUS)
    table = neighbors._outputs(len(scan), MAX_NEIGHBORS, len(scan), t.device)
    rows = neighbors._warp_rows(table, len(scan), neighbors._sorts_in_kernel(t.device))  # the op sorts after, on CUDA
    args = [neighbors._support_cloud(grid, wscan, 0), RADIUS, 0, rows]

    def run():
        neighbors.wp.launch(neighbors.K.radius_query_self, len(scan), inputs=args, device=wdevice)

    timed(run)


@pytest.mark.benchmark(group="radius 0.6 m / 32, 120k (query only)")
@pytest.mark.parametrize("workers", [1, -1])
def test_radius_query_ckdtree(benchmark, scan, tree, workers):
    benchmark.pedantic(
        tree.query, args=(scan,), kwargs={"k": MAX_NEIGHBORS, "distance_upper_bound": RADIUS, "workers": workers},
        **ROUNDS,
    )


@pytest.mark.benchmark(group="knn k=16, 120k (build + query)")
def test_knn_kdd_warp(timed, device, scan):
    t = torch.from_numpy(scan).to(device)
    timed(knn, t, t, K)


@pytest.mark.benchmark(group="normals k=16, 120k")
def test_normals_kdd_warp(timed, device, scan):
    """``estimate_normals`` (kNN + float64 PCA) on the scan: kdd_warp alone (the GPU suite's normals case)."""
    timed(estimate_normals, torch.from_numpy(scan).to(device), k=K)


@pytest.mark.benchmark(group="knn k=16, 120k (build + query)")
@pytest.mark.parametrize("workers", [1, -1])
def test_knn_ckdtree(benchmark, scan, workers):
    benchmark.pedantic(lambda: cKDTree(scan).query(scan, k=K, workers=workers), **ROUNDS)


@pytest.mark.benchmark(group="knn k=16, 120k (build + query)")
def test_knn_open3d(benchmark, o3d_index):
    o3d, pts = o3d_index

    def run():
        nns = o3d.core.nns.NearestNeighborSearch(pts)
        nns.knn_index()
        return nns.knn_search(pts, K)

    benchmark.pedantic(run, **ROUNDS)
