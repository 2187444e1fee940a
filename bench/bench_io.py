"""File readers (issue 18): the checked readers against the unchecked numpy calls they replaced, same files, same run.

``read_bin`` (size check + the width detection on the first 2048 points) vs the unchecked ``np.fromfile`` reader
on the real KITTI frame (124 668 points) when ``../shared/data`` exists, else a 120 k-point synthetic-size file;
``read_kitti_poses`` (line by line, file:line errors) vs ``np.loadtxt`` on 4541 poses (KITTI 00's length).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kdd_warp.datasets.io import read_bin, read_kitti_poses, write_kitti_poses

KITTI_FRAME = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti00_pair" / "000000_xyzi.bin"


@pytest.fixture(scope="module")
def scan_file(tmp_path_factory) -> Path:
    if KITTI_FRAME.is_file():
        return KITTI_FRAME
    rng = np.random.default_rng(0)
    path = tmp_path_factory.mktemp("io") / "scan.bin"
    rng.normal(size=(120_000, 4)).astype(np.float32).tofile(path)
    return path


@pytest.fixture(scope="module")
def pose_file(tmp_path_factory) -> Path:
    poses = np.tile(np.eye(4), (4541, 1, 1))
    poses[:, :3, 3] = np.random.default_rng(1).normal(size=(4541, 3)) * 100
    path = tmp_path_factory.mktemp("io") / "poses.txt"
    write_kitti_poses(path, poses)
    return path


@pytest.mark.benchmark(group="read_bin")
def test_read_bin_kdd_warp(benchmark, scan_file):
    benchmark(read_bin, scan_file)


def _unchecked_read_bin(path):
    """The reader before issue 18: no size check (np.fromfile drops a partial point), no width detection."""
    raw = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    return np.ascontiguousarray(raw[:, :3]), np.ascontiguousarray(raw[:, 3])


@pytest.mark.benchmark(group="read_bin")
def test_read_bin_unchecked_numpy(benchmark, scan_file):
    benchmark(_unchecked_read_bin, scan_file)


@pytest.mark.benchmark(group="read_kitti_poses")
def test_read_kitti_poses_kdd_warp(benchmark, pose_file):
    benchmark(read_kitti_poses, pose_file)


@pytest.mark.benchmark(group="read_kitti_poses")
def test_read_kitti_poses_numpy_loadtxt(benchmark, pose_file):
    benchmark(lambda: np.loadtxt(pose_file, ndmin=2))
