"""ScanPreprocessor (fused crop + deskew + two-stage first-point voxel subsampling) against a numpy reference:
range mask, scipy's matrix exponential for the deskew, ``np.unique`` first occurrences for the voxels."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import warp as wp
from scipy.linalg import expm

from kdd_warp.se3 import hat
from kdd_warp.structures.sweep import ScanPreprocessor


def first_per_voxel(points: np.ndarray, voxel: float) -> np.ndarray:
    """Rows of the lowest-index point of each voxel ``floor(p / v)`` (float64 of the float32 coordinates), in
    input order."""
    keys = np.floor(points.astype(np.float64) / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return np.sort(first)


def reference(points, stamps, motion_xi, min_range, max_range, va, vb):
    r = np.linalg.norm(points.astype(np.float64), axis=1)
    keep = (r >= min_range) & (r <= max_range)
    p = points[keep].astype(np.float64)
    if stamps is not None:
        M = np.zeros((4, 4))
        M[:3, :3], M[:3, 3] = hat(motion_xi[3:]), motion_xi[:3]
        p = np.stack([(expm((s - 1.0) * M) @ np.r_[x, 1.0])[:3] for s, x in zip(stamps[keep], p, strict=True)])
    scan = p.astype(np.float32)
    frame = scan[first_per_voxel(scan, va)]
    return scan, frame, frame[first_per_voxel(frame, vb)]


@pytest.mark.parametrize("deskewed", [False, True])
def test_matches_numpy_reference(device, deskewed):
    rng = np.random.default_rng(0)
    n = 6000
    points = (rng.normal(size=(n, 3)) * [20.0, 20.0, 2.0]).astype(np.float32)
    points[:50] = points[50:100]  # duplicates
    points[100:110] = [0.05, 0.0, 0.0]  # inside min_range
    points[110:120] = [90.0, 0.0, 0.0]  # beyond max_range
    stamps = rng.random(n) if deskewed else None
    xi = np.array([1.0, -0.2, 0.05, 0.01, -0.02, 0.1])
    pre = ScanPreprocessor(0.5, 60.0, 0.5, 1.5, torch.device(device))
    out = pre(torch.tensor(points, device=device), None if stamps is None else torch.tensor(stamps, device=device),
              expm(np.block([[hat(xi[3:]), xi[:3, None]], [np.zeros((1, 4))]])))
    expected = reference(points, stamps, xi, 0.5, 60.0, 0.5, 1.5)
    scan, frame, source = (t.cpu().numpy() for t in out)
    assert all(t.dtype == torch.float32 and t.device.type == device.split(":")[0] for t in out)
    if deskewed:  # float32 rounding: within 2e-4 m of the float64 reference
        np.testing.assert_allclose(scan, expected[0], atol=2e-4)
    else:
        np.testing.assert_array_equal(scan, expected[0])
    # the voxel stages, on the kernel's own scan (a rounded point may sit across a voxel face from the reference)
    np.testing.assert_array_equal(frame, scan[first_per_voxel(scan, 0.5)])
    np.testing.assert_array_equal(source, frame[first_per_voxel(frame, 1.5)])
    assert source.shape[0] < frame.shape[0] < scan.shape[0] <= n - 20  # the 20 planted out-of-range points go


def test_seconds_are_rescaled_and_buffers_are_reused(device):
    rng = np.random.default_rng(1)
    pre = ScanPreprocessor(0.0, 100.0, 0.5, 1.5, torch.device(device))
    motion = expm(np.block([[hat(np.array([0.0, 0.0, 0.2])), np.array([[1.0], [0.0], [0.0]])], [np.zeros((1, 4))]]))
    big = torch.tensor(rng.uniform(-30, 30, (5000, 3)), dtype=torch.float32, device=device)
    fractions = torch.tensor(rng.random(5000), device=device)
    a = pre(big, fractions, motion)
    small = pre(big[:100], None, motion)  # a smaller sweep reuses the buffers ...
    assert small[0].shape == (100, 3)
    b = pre(big, 50.0 + 0.1 * fractions, motion)  # ... seconds spanning 0.1 s map onto their own range
    lo, hi = fractions.min(), fractions.max()
    c = pre(big, (fractions - lo) / (hi - lo), motion)
    torch.testing.assert_close(b[0], c[0], atol=1e-5, rtol=0)
    assert not torch.equal(a[0], pre(big, None, motion)[0])  # deskew happened
    constant = pre(big, torch.full((5000,), 7.0, dtype=torch.float64, device=device), motion)  # all at the end
    torch.testing.assert_close(constant[0], pre(big, None, motion)[0], atol=1e-6, rtol=0)
    empty = pre(big[:0], None, motion)
    assert all(t.shape == (0, 3) for t in empty)


def test_deskew_is_exact_at_the_sweep_ends(device):
    """s = 1 leaves a point alone; s = 0 applies the whole inverse sweep motion (float64 reference)."""
    xi = np.array([1.2, -0.3, 0.05, 0.01, -0.02, 0.15])
    motion = expm(np.block([[hat(xi[3:]), xi[:3, None]], [np.zeros((1, 4))]]))
    p = np.array([[10.0, -5.0, 1.0], [3.0, 20.0, -1.5]], dtype=np.float32)
    pre = ScanPreprocessor(0.0, 100.0, 0.5, 1.5, torch.device(device))
    for s, T in ((1.0, np.eye(4)), (0.0, np.linalg.inv(motion))):
        stamps = torch.tensor([s, s, 0.0, 1.0], dtype=torch.float64, device=device)  # pins the range to [0, 1]
        pts = torch.tensor(np.concatenate([p, [[50.0, 0, 0], [0, 50.0, 0]]]), dtype=torch.float32, device=device)
        scan = pre(pts, stamps, motion)[0][:2].double().cpu().numpy()
        np.testing.assert_allclose(scan, p @ T[:3, :3].T + T[:3, 3], atol=2e-5)


def test_queued_pass_equals_a_call_and_exposes_its_source_rows(device):
    """``queue`` then ``collect`` is a call: the same clouds; between them ``source_rows`` holds the registration
    points and their count on the device; an empty sweep queues nothing and collects empty clouds."""
    rng = np.random.default_rng(3)
    pre = ScanPreprocessor(0.5, 60.0, 0.5, 1.5, torch.device(device))
    points = torch.tensor(rng.normal(size=(4000, 3)) * [20.0, 20.0, 2.0], dtype=torch.float32, device=device)
    stamps = torch.tensor(rng.random(4000), device=device)
    motion = expm(np.block([[hat(np.array([0.0, 0.0, 0.1])), np.array([[0.5], [0.0], [0.0]])], [np.zeros((1, 4))]]))
    expected = pre(points, stamps, motion)
    pre.queue(points, stamps, motion)
    rows, count = pre.source_rows
    n = int(wp.to_torch(count)[0].item())
    torch.testing.assert_close(wp.to_torch(rows)[:n], expected.source, rtol=0, atol=0)
    for a, b in zip(pre.collect(), expected, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    pre.queue(points[:0], None, motion)
    assert all(t.shape == (0, 3) for t in pre.collect())
