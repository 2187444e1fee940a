"""Voxel subsampling of the 120k-point 64-beam scan (the neighbour benchmark's cloud), per mode, and the
odometry's sweep preprocessor on it.

Run: ``pytest bench/bench_subsample.py --benchmark-only`` (Warp's CPU back-end runs one thread; CUDA too where
available: see ``bench/conftest.py``).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from clouds import lidar_scan

from kdd_warp import grid_subsample
from kdd_warp.se3 import se3_exp
from kdd_warp.structures.sweep import ScanPreprocessor

VOXEL = 0.3


@pytest.fixture(scope="module")
def scan() -> torch.Tensor:
    return torch.from_numpy(lidar_scan(seed=0))


@pytest.mark.parametrize("mode", ["first", "barycenter", "center_nearest"])
def test_subsample_kdd_warp(benchmark, timed, device, scan, mode):
    benchmark.group = f"grid_subsample 120k, v = {VOXEL} m, {mode}"
    timed(grid_subsample, scan.to(device), VOXEL, mode=mode)


@pytest.mark.parametrize("deskew", [True, False])
def test_sweep_preprocess_kdd_warp(benchmark, timed, device, scan, deskew):
    """The odometry's fused crop + deskew + two-stage first-point pass (``ScanPreprocessor``) on the same
    scan: range 1–80 m, voxels 0.5 / 1.5 m, a 1 m sweep motion."""
    benchmark.group = f"sweep preprocess 120k, 0.5 / 1.5 m, deskew={deskew}"
    preprocess = ScanPreprocessor(1.0, 80.0, 0.5, 1.5, torch.device(device))
    stamps = torch.linspace(0.0, 1.0, scan.shape[0], dtype=torch.float64, device=device) if deskew else None
    motion = se3_exp(np.array([1.0, 0.1, 0.02, 0.002, 0.001, 0.02]))
    timed(preprocess, scan.to(device), stamps, motion)
