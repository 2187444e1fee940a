"""run_sequence with the real odometry: a corrupt frame mid-run is flagged lost and the run finishes."""

from __future__ import annotations

import json

import numpy as np

from kdd_warp.datasets import generate_sequence, open_sequence
from kdd_warp.evaluation.metrics import absolute_trajectory_error, read_poses
from kdd_warp.odometry.config import OdometryConfig
from kdd_warp.runner import run_sequence


def test_nan_frame_is_lost_and_the_run_goes_on(tmp_path):
    root = generate_sequence(tmp_path / "seq", n_frames=5, seed=1, n_azimuth=1000)
    scan = np.fromfile(root / "velodyne" / "000002.bin", dtype=np.float32).reshape(-1, 4)
    scan[100, 0] = np.nan
    scan.tofile(root / "velodyne" / "000002.bin")
    summary = run_sequence(open_sequence(root), tmp_path / "out", OdometryConfig(mode="icp"))
    assert summary.complete and summary.frames == 5
    assert summary.lost_frames == [2] and [b["frame"] for b in summary.bad_frames] == [2]
    assert "000002.bin" in summary.bad_frames[0]["file"]
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["lost_frames"] == [2]
    _, est = read_poses(tmp_path / "out" / "poses_kitti.txt")
    _, gt = read_poses(root / "poses.txt")
    # frame 2 keeps the constant-velocity pose (10 m/s, smooth), the others are registered
    assert absolute_trajectory_error(gt, est)["rmse"] < 0.2
