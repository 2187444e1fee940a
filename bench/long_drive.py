"""The long ICP-mode drive of issue 15 (tests/test_far_origin.py runs the same drive): kdd_warp's KDDOdometry and
KISS-ICP (Python API) on one generated sequence, final position error and frames/s.

Run: ``python bench/long_drive.py [--frames N] [--no-kiss]`` (one torch thread; Warp's CPU back-end runs one).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from kdd_warp.odometry.config import OdometryConfig
from kdd_warp.odometry.pipeline import KDDOdometry

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_far_origin import DRIVE_FRAMES, drive, path_length  # noqa: E402  (the test's drive, one definition)


def run_kdd(frames) -> tuple[np.ndarray, int, float]:
    odo = KDDOdometry(OdometryConfig(mode="icp"))
    start = time.perf_counter()
    for f in frames:
        odo.register_frame(torch.from_numpy(f))
    elapsed = time.perf_counter() - start
    return np.stack(odo.poses), sum(r.lost for r in odo.frames), len(frames) / elapsed


def run_kiss(frames, initial_threshold: float | None = None) -> tuple[np.ndarray, float]:
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    config = KISSConfig()  # KISS-ICP's defaults: max_range 100 m, voxel max_range / 100 (as its load_config)
    config.mapping.voxel_size = config.data.max_range / 100.0
    config.data.deskew = False
    config.registration.max_num_threads = 1
    if initial_threshold is not None:
        config.adaptive_threshold.initial_threshold = initial_threshold
    kiss = KissICP(config)
    poses = []
    start = time.perf_counter()
    for f in frames:
        kiss.register_frame(f.astype(np.float64), np.zeros(0))
        poses.append(kiss.last_pose.copy())
    elapsed = time.perf_counter() - start
    return np.stack(poses), len(frames) / elapsed


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=DRIVE_FRAMES)
    parser.add_argument("--no-kiss", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    t = time.perf_counter()
    frames, gt = drive(args.frames)
    length = path_length(gt)
    print(f"drive: {args.frames} frames, {length:.0f} m, {np.mean([len(f) for f in frames]):.0f} points/sweep, "
          f"generated in {time.perf_counter() - t:.1f} s")
    poses, lost, fps = run_kdd(frames)
    err = float(np.linalg.norm(poses[-1][:3, 3] - gt[-1][:3, 3]))
    print(f"kdd_warp icp: lost {lost}, final error {err:.2f} m ({100 * err / length:.3f} %), {fps:.1f} frames/s")
    if not args.no_kiss:  # defaults, and an initial threshold above the unprimed first step (3 m)
        for threshold in (None, 4.0):
            kposes, kfps = run_kiss(frames, threshold)
            kerr = float(np.linalg.norm(kposes[-1][:3, 3] - gt[-1][:3, 3]))
            print(f"KISS-ICP 1.3 (initial_threshold {threshold or 'default 2.0'}, 1 thread): final error "
                  f"{kerr:.2f} m ({100 * kerr / length:.3f} %), {kfps:.1f} frames/s")


if __name__ == "__main__":
    main()
