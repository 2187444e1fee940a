"""estimate_normals against a float64 numpy PCA on cKDTree neighbourhoods."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from kdd_warp import estimate_normals


def _reference(points: np.ndarray, rows: list[np.ndarray], viewpoint) -> tuple[np.ndarray, np.ndarray]:
    normals = np.zeros_like(points, dtype=np.float64)
    curvature = np.zeros(len(points))
    for i, row in enumerate(rows):
        if len(row) < 3:
            continue
        q = points[row].astype(np.float64)
        lam, vec = np.linalg.eigh(np.cov(q.T, bias=True))
        n = vec[:, 0]
        normals[i] = n if n @ (np.asarray(viewpoint) - points[i]) >= 0 else -n
        curvature[i] = max(lam[0], 0.0) / lam.sum()
    return normals, curvature


def _surface(n: int, seed: int) -> np.ndarray:
    """A noisy wavy sheet plus a sphere: well-defined normals of every orientation."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-3, 3, (n // 2, 2))
    sheet = np.column_stack([xy, 0.3 * np.sin(xy[:, 0]) * np.cos(xy[:, 1]) + rng.normal(0, 0.005, n // 2)])
    d = rng.normal(size=(n - n // 2, 3))
    sphere = d / np.linalg.norm(d, axis=1, keepdims=True) * 1.5 + np.array([0.0, 0.0, 4.0])
    return np.concatenate([sheet, sphere])


def _check(points, out, rows, viewpoint, share=0.99):
    normals, curvature = (x.cpu().numpy().astype(np.float64) for x in out)
    ref_n, ref_c = _reference(points, rows, viewpoint)
    agree = np.abs(np.sum(normals * ref_n, axis=1)) > 1 - 1e-6
    defined = ref_c < 0.2  # near-isotropic neighbourhoods have no stable normal direction
    assert agree[defined].mean() >= share
    np.testing.assert_allclose(curvature, ref_c, atol=1e-5)
    facing = np.sum(normals * (np.asarray(viewpoint) - points), axis=1)
    assert (facing >= -1e-6).all()


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_knn_normals_match_reference(device, dtype):
    pts = _surface(3000, 0).astype(dtype)
    out = estimate_normals(torch.from_numpy(pts).to(device), k=20)
    assert out.normals.shape == (3000, 3) and out.normals.dtype == torch.from_numpy(pts).dtype
    assert out.normals.device.type == device and out.curvature.shape == (3000,)
    _, rows = cKDTree(pts.astype(np.float64)).query(pts.astype(np.float64), 20)
    _check(pts, out, list(rows), (0.0, 0.0, 0.0))
    np.testing.assert_allclose(np.linalg.norm(out.normals.cpu().numpy(), axis=1), 1.0, atol=1e-6)


def test_radius_normals_and_isolated_points(device):
    pts = _surface(2000, 1)
    pts = np.concatenate([pts, [[50.0, 50.0, 50.0], [60.0, 0.0, 0.0], [60.1, 0.0, 0.0]]])  # 1 and 2 neighbours
    viewpoint = (1.0, -2.0, 10.0)
    out = estimate_normals(torch.from_numpy(pts).to(device), radius=0.4, k=40, viewpoint=viewpoint)
    tree = cKDTree(pts)
    rows = []
    for i, row in enumerate(tree.query_ball_point(pts, 0.4)):
        d = np.linalg.norm(pts[row] - pts[i], axis=1)
        rows.append(np.asarray(row)[np.argsort(d, kind="stable")][:40])
    _check(pts, out, rows, viewpoint)
    normals = out.normals.cpu().numpy()
    assert (normals[-3:] == 0).all() and (out.curvature.cpu().numpy()[-3:] == 0).all()


def test_exact_plane_and_line(device):
    g = np.arange(20, dtype=np.float64)
    plane = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2) * 0.1
    plane = np.column_stack([plane, np.full(len(plane), 2.0)])
    out = estimate_normals(torch.from_numpy(plane).to(device), k=12)
    np.testing.assert_allclose(out.normals.cpu().numpy(), np.tile([0.0, 0.0, -1.0], (len(plane), 1)), atol=1e-12)
    np.testing.assert_allclose(out.curvature.cpu().numpy(), 0.0, atol=1e-12)
    line = np.outer(np.linspace(0, 1, 50), [1.0, 2.0, 2.0]) / 3.0 + 5.0
    n = estimate_normals(torch.from_numpy(line).to(device), k=8).normals.cpu().numpy()
    np.testing.assert_allclose(n @ np.array([1.0, 2.0, 2.0]) / 3.0, 0.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)


def test_devices_agree(device, warp_cpu):
    if device == "cpu":
        pytest.skip("compares a CUDA run with the CPU run")
    pts = torch.from_numpy(_surface(3000, 2))
    cpu = estimate_normals(pts, radius=0.3)
    gpu = estimate_normals(pts.to(device), radius=0.3)
    # float32 neighbour search: a point at the radius may fall either side on another device
    same = (gpu.normals.cpu() - cpu.normals).abs().amax(1) < 1e-9
    same &= (gpu.curvature.cpu() - cpu.curvature).abs() < 1e-9
    assert same.float().mean() > 0.999


def test_empty_and_bad_input(device):
    empty = estimate_normals(torch.zeros((0, 3), device=device))
    assert empty.normals.shape == (0, 3) and empty.curvature.shape == (0,)
    pts = torch.rand((50, 3), device=device)
    with pytest.raises(ValueError, match="radius"):
        estimate_normals(pts, radius=0.0)
    with pytest.raises(ValueError, match="k"):
        estimate_normals(pts, k=0)
    with pytest.raises(ValueError, match="viewpoint"):
        estimate_normals(pts, viewpoint=(0.0, float("nan"), 0.0))
    with pytest.raises(ValueError, match="viewpoint"):
        estimate_normals(pts, viewpoint=(0.0, 1.0))
    with pytest.raises(ValueError, match="points"):
        estimate_normals(pts[:, :2])
    with pytest.raises(TypeError, match="points"):
        estimate_normals(pts.int())
