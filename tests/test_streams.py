"""Ops run on torch's current CUDA stream: queued behind work still running on a side stream, they see its results."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from clouds import lidar_scan

from kdd_warp import icp, knn
from kdd_warp.structures.voxel_map import VoxelHashMap

pytestmark = [pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")]


def behind_a_sleep(stream: torch.cuda.Stream, t: torch.Tensor) -> torch.Tensor:
    """A copy of ``t`` made on ``stream`` after ~50 ms of GPU sleep there: an op on another stream reads it early."""
    with torch.cuda.stream(stream):
        torch.cuda._sleep(100_000_000)
        return t.clone()


def test_ops_queue_on_a_side_stream():
    points = torch.as_tensor(lidar_scan(3, columns=200), dtype=torch.float32, device="cuda")
    moved = points + torch.tensor([0.2, -0.1, 0.05], device="cuda")
    want_knn = knn(points, moved, 4)
    want_icp = icp(moved, points, max_correspondence_distance=1.0)
    m = VoxelHashMap(voxel_size=1.0, device="cuda")
    m.insert(points)
    want_near = m.nearest(moved).distance
    torch.cuda.synchronize()  # the side stream starts after all of that
    side = torch.cuda.Stream()
    for _ in range(2):  # the second time with the stream's Warp wrapper made already
        late = behind_a_sleep(side, moved)
        with torch.cuda.stream(side):
            got_knn = knn(points, late, 4)
            got_icp = icp(behind_a_sleep(side, moved), points, max_correspondence_distance=1.0)
            got_near = m.nearest(behind_a_sleep(side, moved)).distance
        side.synchronize()
        assert torch.equal(got_knn.indices, want_knn.indices)
        np.testing.assert_allclose(got_icp.transformation, want_icp.transformation, atol=1e-9)
        assert torch.equal(got_near, want_near)
