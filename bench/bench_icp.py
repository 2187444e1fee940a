"""kdd_warp `icp` vs Open3D `registration_icp` (point-to-plane), same iteration count; Open3D also at one thread.

Open3D's OpenMP pool ignores threadpoolctl, so the one-thread run is a subprocess started with
``OMP_NUM_THREADS=1`` that times the same registration and prints its mean. kdd_warp builds the target's hash grid
once per call (``SupportIndex``); Warp's CPU back-end runs one thread.

``test_scan_to_map`` times the odometry's ICP stage on the same pair: the source against a ``VoxelHashMap`` of the
target (v = 0.5 m), the fused scan-to-map system with a search cache and the device-side Gauss-Newton loop, 30
iterations (``KDDOdometry``'s per-frame ICP).

Run: ``pytest bench/bench_icp.py -s`` (needs open3d and ../shared/data/small_gicp_pair). For before/after
comparisons on the shared machine, ``python bench/bench_icp.py LABEL`` prints min-of-21 single-thread CPU times
(``time.process_time``) of ICP, the scan-to-map run on a 64-beam scan, 200 k-pair normal equations and a gated map
insert; run it alternately against two checkouts (``PYTHONPATH=/tmp/before python bench/bench_icp.py A``).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
import timeit
from pathlib import Path

import numpy as np
import pytest
import torch

from kdd_warp.ops.icp import icp
from kdd_warp.structures.gauss_newton import DeviceGaussNewton
from kdd_warp.structures.voxel_map import ScanInputs, VoxelHashMap

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "small_gicp_pair"
ITERATIONS, RADIUS, VOXEL, ROUNDS = 30, 1.0, 0.25, 5
TIMES: dict[str, float] = {}

OPEN3D_SCRIPT = f"""
import sys, time
import numpy as np
import open3d as o3d
src, tgt = (o3d.io.read_point_cloud(p).voxel_down_sample({VOXEL}) for p in sys.argv[1:3])
tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=1.0, max_nn=30))
est = o3d.pipelines.registration.TransformationEstimationPointToPlane()
crit = o3d.pipelines.registration.ICPConvergenceCriteria(1e-12, 1e-12, {ITERATIONS})
reg = lambda: o3d.pipelines.registration.registration_icp(src, tgt, {RADIUS}, np.eye(4), est, crit)
reg()
times = []
for _ in range({ROUNDS}):
    t = time.perf_counter(); reg(); times.append(time.perf_counter() - t)
print(sorted(times)[len(times) // 2])
"""


@pytest.fixture(scope="module")
def pair():
    o3d = pytest.importorskip("open3d")
    if not DATA.is_dir():
        pytest.skip(f"no data at {DATA}")
    plys = sorted(DATA.glob("*.ply"))
    src, tgt = (o3d.io.read_point_cloud(str(p)).voxel_down_sample(VOXEL) for p in plys[:2])
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=1.0, max_nn=30))
    return o3d, src, tgt, plys[:2]


@pytest.mark.parametrize("system", ["open3d", "open3d_1thread", "kdd_warp"])
def test_icp(benchmark, pair, system):
    o3d, src, tgt, plys = pair
    benchmark.group = "icp-point-to-plane"
    if system == "open3d_1thread":
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        out = subprocess.run([sys.executable, "-c", OPEN3D_SCRIPT, *map(str, plys)], env=env, check=True,
                             capture_output=True, text=True)
        TIMES[system] = float(out.stdout.strip().splitlines()[-1])
        benchmark.extra_info["subprocess_median_s"] = TIMES[system]
        benchmark.pedantic(lambda: None, rounds=1, iterations=1)  # the timing is the subprocess's
    else:
        if system == "kdd_warp":
            s, t = (torch.tensor(np.asarray(c.points)) for c in (src, tgt))
            n = torch.tensor(np.asarray(tgt.normals))
            icp(s, t, None, RADIUS, 10.0, 2, 1e-12, n)  # warm-up
            run = lambda: icp(s, t, None, RADIUS, 10.0, ITERATIONS, 1e-12, n)  # noqa: E731
        else:
            est = o3d.pipelines.registration.TransformationEstimationPointToPlane()
            crit = o3d.pipelines.registration.ICPConvergenceCriteria(1e-12, 1e-12, ITERATIONS)
            run = lambda: o3d.pipelines.registration.registration_icp(src, tgt, RADIUS, np.eye(4), est, crit)  # noqa: E731
        benchmark.pedantic(run, rounds=ROUNDS, iterations=1)
        TIMES[system] = benchmark.stats.stats.median
    if len(TIMES) == 3:
        print(f"\n{len(src.points)} source / {len(tgt.points)} target points, {ITERATIONS} iterations")
        for name, t in TIMES.items():
            print(f"{name}: {t * 1e3:.1f} ms (kdd_warp / {name} = {TIMES['kdd_warp'] / t:.2f})")


def test_scan_to_map(benchmark, pair):
    _, src, tgt, _ = pair
    benchmark.group = "scan-to-map"
    m = VoxelHashMap(voxel_size=0.5, max_range=200.0)
    m.insert(torch.tensor(np.asarray(tgt.points)))
    source = torch.tensor(np.asarray(src.points), dtype=torch.float32)
    gn, inputs = DeviceGaussNewton("cpu"), ScanInputs("cpu")

    def run():  # the odometry's way: load the persistent inputs, replay the captured loop
        inputs.load(source, RADIUS, 0.3, RADIUS)
        system = m.icp_launcher(inputs, gn)
        return gn.run(system.launch, np.eye(4), ITERATIONS, 1e-12, key=system.key)

    run()
    benchmark.pedantic(run, rounds=ROUNDS, iterations=1)


def main(label: str) -> None:
    import open3d as o3d

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from clouds import lidar_scan

    from kdd_warp.ops.icp import icp_normal_equations
    from kdd_warp.se3 import se3_exp

    torch.set_num_threads(1)
    plys = sorted(DATA.glob("*.ply"))
    src, tgt = (o3d.io.read_point_cloud(str(p)).voxel_down_sample(VOXEL) for p in plys[:2])
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=1.0, max_nn=30))
    s, t, n = (torch.from_numpy(np.asarray(x)) for x in (src.points, tgt.points, tgt.normals))
    scan = torch.from_numpy(lidar_scan(seed=0))
    m = VoxelHashMap(voxel_size=1.0, max_range=100.0)
    m.insert(scan)
    T = se3_exp(np.array([0.2, -0.1, 0.05, 0.01, 0.005, 0.02]))
    source = ((scan[::4] - torch.from_numpy(T[:3, 3])) @ torch.from_numpy(T[:3, :3])).float()
    gn, inputs = DeviceGaussNewton("cpu"), ScanInputs("cpu")

    def scan_to_map():
        inputs.load(source, 1.0, 0.3, 1.0)
        system = m.icp_launcher(inputs, gn)
        return gn.run(system.launch, np.eye(4), ITERATIONS, 1e-6, key=system.key)

    pairs = torch.from_numpy(np.random.default_rng(0).uniform(-10, 10, (200_000, 3)))
    uncertainty = torch.from_numpy(np.random.default_rng(1).uniform(0, 1, scan.shape[0])).float()
    cases = {
        "icp": lambda: icp(s, t, None, RADIUS, 10.0, ITERATIONS, 1e-12, n),
        "scan_to_map": scan_to_map,
        "normal_equations_200k": lambda: icp_normal_equations(pairs, pairs, T, 0.5),
        "insert": lambda: VoxelHashMap(voxel_size=0.5, initial_capacity=1 << 16,
                                       point_max_uncertainty=0.9).insert(scan, uncertainty),
    }
    best = {name: min(timeit.repeat(f, timer=time.process_time, number=1, repeat=22)[1:])  # the first warms up
            for name, f in cases.items()}
    print(label, " ".join(f"{name}={1e3 * t:.2f}ms" for name, t in best.items()), flush=True)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "")
