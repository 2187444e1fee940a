"""Min-of-7 wall times (one torch thread) of the kdd_warp CPU benchmark cases, for before/after comparisons on a
shared machine: run it alternately on two checkouts (e.g. ``PYTHONPATH=/tmp/before python bench/ab_min_times.py A``
from outside the repository, then ``python bench/ab_min_times.py B``). Cases: radius 0.6 m / 32 and kNN k = 16
self-queries on the 120k-point scan (bench_neighbors), point-to-plane ICP on small_gicp_pair at 0.25 m
(bench_icp: radius 1 m, κ = 10, 30 iterations), grid_subsample at 0.3 m (bench_subsample)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from clouds import lidar_scan  # noqa: E402

import kdd_warp  # noqa: E402


def main() -> None:
    import open3d as o3d

    torch.set_num_threads(1)
    scan = torch.from_numpy(lidar_scan(seed=0))
    plys = sorted((ROOT.parent / "shared" / "data" / "small_gicp_pair").glob("*.ply"))
    src, tgt = (o3d.io.read_point_cloud(str(p)).voxel_down_sample(0.25) for p in plys[:2])
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=1.0, max_nn=30))
    s, t, n = (torch.from_numpy(np.asarray(x)) for x in (src.points, tgt.points, tgt.normals))
    cases = {
        "radius": lambda: kdd_warp.radius_neighbors(scan, scan, 0.6, 32),
        "knn": lambda: kdd_warp.knn(scan, scan, 16),
        "icp": lambda: kdd_warp.icp(s, t, None, 1.0, 10.0, 30, 1e-12, n),
        "subsample_first": lambda: kdd_warp.grid_subsample(scan, 0.3, mode="first"),
        "subsample_barycenter": lambda: kdd_warp.grid_subsample(scan, 0.3, mode="barycenter"),
    }
    out = []
    for name, f in cases.items():
        f()
        times = []
        for _ in range(7):
            start = time.perf_counter()
            f()
            times.append(time.perf_counter() - start)
        out.append(f"{name}={1e3 * min(times):.1f}ms")
    print(sys.argv[1] if len(sys.argv) > 1 else "", " ".join(out), flush=True)


if __name__ == "__main__":
    main()
