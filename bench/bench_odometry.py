"""KDDOdometry vs KISS-ICP on the same synthetic sequence: frames/s, drift, local map memory.

Run: ``pytest bench/bench_odometry.py -s --benchmark-disable-gc`` (prints a side-by-side table).
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from kdd_warp.datasets.synthetic import SyntheticScene, simulate_scan
from kdd_warp.odometry.config import OdometryConfig
from kdd_warp.odometry.pipeline import KDDOdometry
from kdd_warp.ops.icp import rotation_angle

N_FRAMES, N_AZIMUTH, SPEED = 20, 2000, 4.0
ROWS: dict[str, dict] = {}


@pytest.fixture(scope="module")
def frames():
    scene = SyntheticScene(seed=2, n_frames=N_FRAMES, speed=SPEED, rate_hz=10.0)
    world = scene.trajectory.poses(scene.frame_time(np.arange(N_FRAMES)))
    scans = [simulate_scan(scene, world[i], None, N_AZIMUTH, 0.01, seed=i) for i in range(N_FRAMES)]
    return scans, np.linalg.inv(world[0]) @ world


def drift(poses, gt):
    """Translation / rotation error of the motion from frame 1 to the last frame."""
    E = np.linalg.inv(np.linalg.inv(gt[1]) @ gt[-1]) @ (np.linalg.inv(poses[1]) @ poses[-1])
    return float(np.linalg.norm(E[:3, 3])), float(np.rad2deg(rotation_angle(E[:3, :3])))


def run_kdd(scans, mode):
    odo = KDDOdometry(OdometryConfig(mode=mode))
    for f in scans[:3]:  # warm-up: Warp module loading / JIT is not timed
        odo.register_frame(f.points)
    odo.reset()
    start = time.perf_counter()
    for f in scans:
        odo.register_frame(f.points)
    return odo.poses, time.perf_counter() - start, odo.map.memory_bytes()


def run_kiss(scans):
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP

    kiss = KissICP(load_config(None))
    poses = []
    start = time.perf_counter()
    for f in scans:
        kiss.register_frame(f.points.astype(np.float64), np.zeros(0))
        poses.append(kiss.last_pose.copy())
    elapsed = time.perf_counter() - start
    return poses, elapsed, kiss.local_map.point_cloud().shape[0] * 12


@pytest.mark.parametrize("system", ["kiss_icp", "kdd_icp", "kdd_fpfh"])
def test_odometry(benchmark, frames, system):
    scans, gt = frames
    run = {"kiss_icp": run_kiss, "kdd_icp": lambda s: run_kdd(s, "icp"),
           "kdd_fpfh": lambda s: run_kdd(s, "fpfh")}[system]
    poses, elapsed, memory = benchmark.pedantic(run, args=(scans,), rounds=1, iterations=1)
    trans, rot = drift(poses, gt)
    ROWS[system] = {"fps": len(scans) / elapsed, "drift_m": trans, "drift_deg": rot, "memory": memory}
    if len(ROWS) == 3:
        base = ROWS["kiss_icp"]
        print(f"\n{N_FRAMES} frames, ~{scans[0].points.shape[0]} points each; travelled "
              f"{np.linalg.norm(gt[-1][:3, 3] - gt[1][:3, 3]):.2f} m after frame 1")
        print("| system | frames/s | drift (m) | drift (deg) | map bytes | map / KISS |")
        for name, r in ROWS.items():
            print(f"| {name} | {r['fps']:.1f} | {r['drift_m']:.3f} | {r['drift_deg']:.3f} | {r['memory']} | "
                  f"{r['memory'] / base['memory']:.2f} |")
