"""Deskew against a known constant-velocity motion, with scipy's matrix exponential as the reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.linalg import expm

from kdd_warp.odometry.deskew import deskew, normalise_timestamps
from kdd_warp.ops.icp import hat


def twist_matrix(xi: np.ndarray) -> np.ndarray:
    M = np.zeros((4, 4))
    M[:3, :3] = hat(xi[3:])
    M[:3, 3] = xi[:3]
    return M


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_deskew_recovers_end_of_sweep_points(device, dtype):
    rng = np.random.default_rng(0)
    xi = np.array([1.2, -0.3, 0.05, 0.01, -0.02, 0.15])  # one sweep: 1.2 m forward, 0.15 rad yaw
    world = rng.uniform(-40, 40, (4000, 3))
    s = rng.random(4000)
    s[:2] = [0.0, 1.0]
    # the sensor at sweep fraction s sits at exp(s·ξ) (start of sweep = identity) and sees p = exp(s·ξ)⁻¹ X
    seen = np.stack([np.linalg.solve(expm(si * twist_matrix(xi)), np.r_[x, 1.0])[:3]
                     for si, x in zip(s, world, strict=True)])
    expected = (world - expm(twist_matrix(xi))[:3, 3]) @ expm(twist_matrix(xi))[:3, :3]
    out = deskew(torch.tensor(seen, dtype=dtype, device=device), torch.tensor(s, device=device),
                 expm(twist_matrix(xi)))
    assert out.dtype == dtype and out.device.type == device.split(":")[0]
    atol = 1e-9 if dtype == torch.float64 else 2e-4
    np.testing.assert_allclose(out.double().cpu().numpy(), expected, atol=atol)


def test_deskew_identity_motion_and_empty(device):
    p = torch.rand(100, 3, dtype=torch.float64, device=device)
    out = deskew(p, torch.rand(100, device=device), np.eye(4))
    torch.testing.assert_close(out, p, rtol=0, atol=1e-12)
    e = torch.zeros((0, 3), device=device)
    assert deskew(e, torch.zeros(0, device=device), np.eye(4)).shape == (0, 3)


def test_normalise_timestamps(device):
    frac = torch.tensor([0.0, 0.25, 1.0, 0.5], device=device)
    torch.testing.assert_close(normalise_timestamps(frac), frac.double())
    seconds = torch.tensor([1.7e9 + 0.05, 1.7e9, 1.7e9 + 0.1], dtype=torch.float64, device=device)
    torch.testing.assert_close(normalise_timestamps(seconds), torch.tensor([0.5, 0.0, 1.0], dtype=torch.float64,
                                                                            device=device))
    relative = torch.tensor([0.0, 0.1, 0.05], device=device)  # 10 Hz sweep in seconds
    torch.testing.assert_close(normalise_timestamps(relative).float(), torch.tensor([0.0, 1.0, 0.5], device=device))
    constant = torch.full((3,), 7.0, device=device)
    torch.testing.assert_close(normalise_timestamps(constant), torch.ones(3, dtype=torch.float64, device=device))
