"""kdd_warp `icp` vs Open3D `registration_icp` (point-to-plane), same iteration count, Open3D also at one thread.

Run: ``pytest bench/bench_icp.py -s`` (needs open3d and ../shared/data/small_gicp_pair).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from kdd_warp.ops.icp import icp

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "small_gicp_pair"
ITERATIONS, RADIUS = 30, 1.0
TIMES: dict[str, float] = {}


@pytest.fixture(scope="module")
def pair():
    o3d = pytest.importorskip("open3d")
    if not DATA.is_dir():
        pytest.skip(f"no data at {DATA}")
    plys = sorted(DATA.glob("*.ply"))
    src, tgt = (o3d.io.read_point_cloud(str(p)).voxel_down_sample(0.25) for p in plys[:2])
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=1.0, max_nn=30))
    return o3d, src, tgt


@pytest.mark.parametrize("system", ["open3d", "open3d_1thread", "kdd_warp"])
def test_icp(benchmark, pair, system):
    o3d, src, tgt = pair
    if system == "kdd_warp":
        s, t = (torch.tensor(np.asarray(c.points)) for c in (src, tgt))
        n = torch.tensor(np.asarray(tgt.normals))
        icp(s, t, None, RADIUS, 10.0, 2, 1e-12, n)  # warm-up
        run = lambda: icp(s, t, None, RADIUS, 10.0, ITERATIONS, 1e-12, n)  # noqa: E731
    else:
        est = o3d.pipelines.registration.TransformationEstimationPointToPlane()
        crit = o3d.pipelines.registration.ICPConvergenceCriteria(1e-12, 1e-12, ITERATIONS)
        run = lambda: o3d.pipelines.registration.registration_icp(src, tgt, RADIUS, np.eye(4), est, crit)  # noqa: E731
        if system == "open3d_1thread":
            threadpoolctl = pytest.importorskip("threadpoolctl")
            inner = run

            def run():
                with threadpoolctl.threadpool_limits(1, "openmp"):
                    return inner()
    benchmark.pedantic(run, rounds=3, iterations=1)
    TIMES[system] = benchmark.stats.stats.mean
    if {"open3d", "kdd_warp"} <= set(TIMES):
        for name, t in TIMES.items():
            print(f"{name}: {t * 1e3:.1f} ms ({t / TIMES['kdd_warp']:.2f}× kdd_warp)")
