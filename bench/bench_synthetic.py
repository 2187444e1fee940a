"""Synthetic LiDAR: one 64 x 2000 sweep ray-cast with kdd_warp (Warp mesh BVH) vs Open3D's
RaycastingScene (Embree) on the same mesh and rays (CPU), and a whole 30-frame sequence written to disk.

Run: ``pytest bench/bench_synthetic.py --benchmark-only``.
"""

from __future__ import annotations

import numpy as np
import pytest

from kdd_warp.datasets.synthetic import HDL64_ELEVATIONS_DEG, SyntheticScene, generate_sequence, simulate_scan

N_AZIMUTH = 2000
ROUNDS = {"rounds": 5, "warmup_rounds": 1, "iterations": 1}


@pytest.fixture(scope="module")
def scene():
    return SyntheticScene(seed=0, n_frames=30)


@pytest.fixture(scope="module")
def pose(scene):
    return scene.trajectory.poses(scene.frame_time(10))[0]


@pytest.fixture(scope="module")
def open3d_scene(scene, pose):
    o3d = pytest.importorskip("open3d")
    raycaster = o3d.t.geometry.RaycastingScene()
    raycaster.add_triangles(o3d.core.Tensor(scene.vertices), o3d.core.Tensor(scene.faces.astype(np.uint32)))
    s = (np.arange(N_AZIMUTH) + 1.0) / N_AZIMUTH
    az = np.repeat(np.pi - 2 * np.pi * s, 64)
    el = np.tile(np.deg2rad(HDL64_ELEVATIONS_DEG), N_AZIMUTH)
    local = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    rays = np.hstack([np.broadcast_to(pose[:3, 3], local.shape), local @ pose[:3, :3].T]).astype(np.float32)
    return raycaster, o3d.core.Tensor(rays)


@pytest.mark.benchmark(group="ray cast 64 x 2000 sweep")
def test_sweep_kdd_warp(benchmark, scene, pose):
    frame = benchmark.pedantic(simulate_scan, args=(scene, pose), kwargs={"n_azimuth": N_AZIMUTH}, **ROUNDS)
    assert frame.points.shape[0] > 100_000


@pytest.mark.benchmark(group="ray cast 64 x 2000 sweep")
def test_sweep_open3d(benchmark, open3d_scene, scene, pose):
    raycaster, rays = open3d_scene

    def run():
        t = raycaster.cast_rays(rays)["t_hit"].numpy()
        return np.count_nonzero((t >= 2.5) & (t <= scene.max_range))

    hits = benchmark.pedantic(run, **ROUNDS)
    ours = simulate_scan(scene, pose, n_azimuth=N_AZIMUTH).points.shape[0]
    assert abs(hits - ours) < 0.002 * ours  # the same scan, up to edge-grazing rays


@pytest.mark.benchmark(group="generate 30-frame sequence")
def test_generate_kdd_warp(benchmark, tmp_path):
    benchmark.pedantic(generate_sequence, args=(tmp_path / "seq",), kwargs={"n_frames": 30, "motion_distortion": True,
                       "range_noise": 0.02}, rounds=2, warmup_rounds=0, iterations=1)
