"""fpfh against Open3D's compute_fpfh_feature and an independent float64 numpy implementation."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from kdd_warp import fpfh
from kdd_warp.ops.neighbors import radius_search


def _cloud(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A wavy sheet and a Gaussian blob, with distinct unit normals (PCA-like directions, jittered).

    Jitter keeps any two normals apart: with equal normals ``|n1·d| = |n2·d|`` and the sign of θ rests on
    rounding, in Open3D as here."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-3, 3, (n - n // 4, 2))
    sheet = np.column_stack([xy, 0.3 * np.sin(xy[:, 0]) * np.cos(xy[:, 1])])
    sheet_normals = np.column_stack([-0.3 * np.cos(xy[:, 0]) * np.cos(xy[:, 1]),
                                     0.3 * np.sin(xy[:, 0]) * np.sin(xy[:, 1]), np.ones(len(xy))])
    blob = rng.normal(size=(n // 4, 3))
    points = np.concatenate([sheet, blob])
    normals = np.concatenate([sheet_normals, rng.normal(size=(n // 4, 3))]) + rng.normal(0, 1e-3, (n, 3))
    return points, normals / np.linalg.norm(normals, axis=1, keepdims=True)


def _pair_features(p1, n1, p2, n2):
    d = p2 - p1
    dist = np.linalg.norm(d)
    if dist == 0:
        return np.zeros(3)
    a1, a2 = n1 @ d / dist, n2 @ d / dist
    if np.arccos(abs(a1)) > np.arccos(abs(a2)):
        n1, n2, d, theta = n2, n1, -d, -a2
    else:
        theta = a1
    v = np.cross(d, n1)
    if np.linalg.norm(v) == 0:
        return np.zeros(3)
    v /= np.linalg.norm(v)
    w = np.cross(n1, v)
    return np.array([np.arctan2(w @ n2, n1 @ n2), v @ n2, theta])


def _reference(points: np.ndarray, normals: np.ndarray, rows: list[np.ndarray]) -> np.ndarray:
    """FPFH from the paper's definition as Open3D implements it, point by point in float64."""
    n = len(points)
    spfh = np.zeros((n, 33))
    for i, row in enumerate(rows):
        for j in row[1:]:
            f = _pair_features(points[i], normals[i], points[j], normals[j])
            bins = np.floor(11 * np.array([(f[0] + np.pi) / (2 * np.pi), (f[1] + 1) / 2, (f[2] + 1) / 2]))
            spfh[i, np.clip(bins, 0, 10).astype(int) + [0, 11, 22]] += 100.0 / (len(row) - 1)
    out = np.zeros((n, 33))
    for i, row in enumerate(rows):
        if len(row) < 2:
            continue
        d2 = np.sum((points[row[1:]] - points[i]) ** 2, axis=1)
        ok = d2 > 0
        acc = (spfh[row[1:]][ok] / d2[ok, None]).sum(0)
        sums = acc.reshape(3, 11).sum(1)
        scale = np.where(sums != 0, 100.0 / np.where(sums != 0, sums, 1.0), 0.0)
        out[i] = acc * np.repeat(scale, 11) + spfh[i]
    return out


def _rows(points: torch.Tensor, radius: float, h: int) -> list[np.ndarray]:
    idx = radius_search(points, points, radius, h, [len(points)], [len(points)])[0].cpu().numpy()
    return [r[r < len(points)] for r in idx]


def test_matches_numpy_reference(device):
    points, normals = _cloud(600, 0)
    points = np.concatenate([points, points[:20], [[40.0, 0.0, 0.0]]])  # duplicates and an isolated point
    normals = np.concatenate([normals, normals[:20], [[0.0, 0.0, 0.0]]])  # a zero normal too
    p, n = torch.from_numpy(points).to(device), torch.from_numpy(normals).to(device)
    out = fpfh(p, n, radius=0.6, max_neighbors=40)
    assert out.shape == (len(points), 33) and out.dtype == torch.float64 and out.device.type == device
    ref = _reference(points, normals, _rows(p, 0.6, 40))
    np.testing.assert_allclose(out.cpu().numpy(), ref, atol=1e-9)
    assert (out[-1] == 0).all()
    # SPFH block (100) + normalised neighbour block (100); 0 without neighbours, 100 with duplicates only
    blocks = out.reshape(-1, 3, 11).sum(2).cpu().numpy()
    assert np.isclose(blocks[..., None], [0.0, 100.0, 200.0], atol=1e-9).any(-1).all()
    assert np.isclose(blocks, 200.0).mean() > 0.9


@pytest.mark.parametrize("radius,max_nn", [(0.5, 100), (0.8, 30)])
def test_matches_open3d(device, radius, max_nn):
    o3d = pytest.importorskip("open3d")
    points, normals = _cloud(3000, 1)
    out = fpfh(torch.from_numpy(points).to(device), torch.from_numpy(normals).to(device), radius, max_nn)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.normals = o3d.utility.Vector3dVector(normals)
    ref = np.asarray(o3d.pipelines.registration.compute_fpfh_feature(
        cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn)).data).T
    # Open3D searches in float64, we in float32: compare where the neighbourhoods of the point and of all
    # its neighbours are the same.
    tree = o3d.geometry.KDTreeFlann(cloud)
    ours = _rows(torch.from_numpy(points), radius, max_nn)
    same = np.array([np.array_equal(np.asarray(tree.search_hybrid_vector_3d(p, radius, max_nn)[1]), r)
                     for p, r in zip(points, ours, strict=True)])
    assert same.mean() > 0.99
    comparable = np.array([same[r].all() for r in ours])
    np.testing.assert_allclose(out.cpu().numpy()[comparable], ref[comparable], atol=1e-9)


def test_float32_input_close_to_float64(device):
    points, normals = _cloud(2000, 2)
    args = [torch.from_numpy(x).to(device) for x in (points, normals)]
    f64 = fpfh(*args, radius=0.5).cpu().numpy()
    f32 = fpfh(*(a.float() for a in args), radius=0.5)
    assert f32.dtype == torch.float32
    close = np.abs(f32.cpu().numpy() - f64).max(1) < 1e-3
    assert close.mean() > 0.98


def test_rigid_invariance(device):
    points, normals = _cloud(1500, 3)
    R = Rotation.random(random_state=3).as_matrix()
    moved = points @ R.T + np.array([100.0, -50.0, 7.0])
    a = fpfh(torch.from_numpy(points).to(device), torch.from_numpy(normals).to(device), 0.5).cpu().numpy()
    b = fpfh(torch.from_numpy(moved).to(device), torch.from_numpy(normals @ R.T).to(device), 0.5).cpu().numpy()
    assert (np.abs(a - b).max(1) < 1e-6).mean() > 0.98


def test_devices_agree(device, warp_cpu):
    if device == "cpu":
        pytest.skip("compares a CUDA run with the CPU run")
    points, normals = (torch.from_numpy(x) for x in _cloud(2000, 4))
    cpu = fpfh(points, normals, 0.5)
    gpu = fpfh(points.to(device), normals.to(device), 0.5).cpu()
    assert ((gpu - cpu).abs().amax(1) < 1e-9).float().mean() > 0.99


def test_empty_and_bad_input(device):
    empty = torch.zeros((0, 3), device=device)
    assert fpfh(empty, empty, 0.5).shape == (0, 33)
    p = torch.rand((30, 3), device=device)
    with pytest.raises(ValueError, match="normals"):
        fpfh(p, p[:10], 0.5)
    with pytest.raises(ValueError, match="radius"):
        fpfh(p, p, -1.0)
    with pytest.raises(TypeError, match="max_neighbors"):
        fpfh(p, p, 0.5, 10.0)
    bad = p.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="normals"):
        fpfh(p, bad, 0.5)
    if device != "cpu":
        with pytest.raises(ValueError, match="normals"):
            fpfh(p, p.cpu(), 0.5)
