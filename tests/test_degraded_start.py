"""An empty or one-point first sweep is skipped (lost, identity pose), so the odometry starts at the first sweep with
enough points exactly as a normal start does (it used to become the bootstrap target: frames off by up to 1 m)."""

from __future__ import annotations

import numpy as np
import pytest
import test_odometry as odometry_tests
import torch

from kdd_warp.odometry.pipeline import KDDOdometry

N_AZIMUTH = 500  # ~31 k points per sweep


def _errors(poses: list[np.ndarray], gt: np.ndarray) -> list[float]:
    """Translation error (m) of each pose relative to the first, against the ground truth."""
    return [float(np.linalg.norm((np.linalg.inv(np.linalg.inv(gt[0]) @ gt[i])
                                  @ (np.linalg.inv(poses[0]) @ poses[i]))[:3, 3])) for i in range(len(poses))]


@pytest.mark.parametrize(("first", "distorted"), [("empty", False), ("one_point", False), ("empty", True)])
def test_degraded_first_sweep_is_skipped(first, distorted):
    """Then the poses from the first usable sweep on equal a normal start's (timestamps deskew the distorted one)."""
    frames, gt, _, _ = odometry_tests.sequence(distorted, n_azimuth=N_AZIMUTH)
    normal = KDDOdometry(odometry_tests.ICP)
    degraded = KDDOdometry(odometry_tests.ICP)
    bad = np.zeros((0 if first == "empty" else 1, 3), dtype=np.float32)
    degraded.register_frame(bad, np.zeros(bad.shape[0]) if distorted else None)
    assert degraded.frames[0].lost
    np.testing.assert_array_equal(degraded.poses[0], np.eye(4))
    for f in frames:
        stamps = torch.from_numpy(f.timestamps) if distorted else None
        normal.register_frame(torch.from_numpy(f.points), stamps)
        degraded.register_frame(torch.from_numpy(f.points), stamps)
    assert not any(r.lost for r in degraded.frames[1:])
    np.testing.assert_array_equal(degraded.poses[1], np.eye(4))
    normal_errors, degraded_errors = _errors(normal.poses, gt), _errors(degraded.poses[1:], gt)
    assert max(normal_errors) < 0.1, normal_errors
    np.testing.assert_allclose(degraded_errors, normal_errors, atol=1e-3)
