"""Voxel subsampling of the 120k-point 64-beam scan (the neighbour benchmark's cloud), per mode.

Run: ``pytest bench/bench_subsample.py --benchmark-only`` (Warp's CPU back-end runs one thread).
"""

from __future__ import annotations

import pytest
import torch
from clouds import lidar_scan

from kdd_warp import grid_subsample

VOXEL = 0.3
ROUNDS = {"rounds": 5, "warmup_rounds": 1, "iterations": 1}


@pytest.fixture(scope="module")
def scan() -> torch.Tensor:
    return torch.from_numpy(lidar_scan(seed=0))


@pytest.mark.parametrize("mode", ["first", "barycenter", "center_nearest"])
def test_subsample_kdd_warp(benchmark, scan, mode):
    benchmark.group = f"grid_subsample 120k, v = {VOXEL} m, {mode}"
    benchmark.pedantic(grid_subsample, args=(scan, VOXEL), kwargs={"mode": mode}, **ROUNDS)
