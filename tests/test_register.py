"""register(): synthetic scenes, input kinds, the TCKDD hook, and the real pairs of ../shared/data."""

from __future__ import annotations

import math

import numpy as np
import pytest
import real_pairs
import torch
from scipy.spatial.transform import Rotation

from kdd_warp import register
from kdd_warp import registration as registration_module
from kdd_warp.result import RegistrationResult


def _scene(n: int, seed: int) -> np.ndarray:
    """A ground plane with a dozen boxes of random size and yaw (box faces only)."""
    rng = np.random.default_rng(seed)
    parts = [np.column_stack([rng.uniform(-20, 20, (n // 3, 2)), np.zeros(n // 3)])]
    per = (n - n // 3) // 12
    for _ in range(12):
        size = rng.uniform(1, 4, 3)
        p = rng.uniform(-0.5, 0.5, (per, 3))
        p[np.arange(per), rng.integers(0, 3, per)] = 0.5 * rng.choice([-1.0, 1.0], per)
        yaw = Rotation.from_euler("z", rng.uniform(0, 2 * np.pi)).as_matrix()
        parts.append((p * size) @ yaw.T + np.array([*rng.uniform(-15, 15, 2), size[2] / 2]))
    return np.concatenate(parts)


def _transform(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [rng.uniform(-180, 180), *rng.uniform(-5, 5, 2)], degrees=True).as_matrix()
    T[:3, 3] = rng.uniform(-3, 3, 3)
    return T


def _errors(estimate: np.ndarray, reference: np.ndarray) -> tuple[float, float]:
    """(translation error m, rotation error deg) of ``estimate`` against ``reference``."""
    E = np.linalg.inv(reference) @ estimate
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(Rotation.from_matrix(E[:3, :3]).magnitude()))


def test_recovers_a_synthetic_transform(device):
    src = _scene(15000, 0)
    T = _transform(1)
    tgt = src @ T[:3, :3].T + T[:3, 3]
    res = register(torch.from_numpy(src).to(device), torch.from_numpy(tgt).to(device), descriptor="fpfh")
    assert isinstance(res, RegistrationResult) and res.converged
    assert res.transformation.dtype == np.float64 and np.isfinite(res.transformation).all()
    dt, dr = _errors(res.transformation, T)
    assert dt < 1e-3 and np.radians(dr) < 1e-4
    assert res.fitness > 0.99 and res.inlier_rmse < res.info["voxel_size"]  # ICP pairs voxel-subsampled points
    assert res.inliers.dtype == np.int64 and res.inliers[:, 0].max() < len(src) and res.inliers[:, 1].max() < len(tgt)
    assert set(res.timings) >= {"downsample", "describe", "match", "ransac", "icp", "total"}
    assert res.info["descriptor"] == "fpfh"


def test_partial_noisy_float32_numpy_and_open3d_inputs():
    o3d = pytest.importorskip("open3d")
    rng = np.random.default_rng(2)
    scene = _scene(20000, 3)
    T = _transform(4)
    src = scene[rng.random(len(scene)) < 0.7].astype(np.float32)
    part = scene[rng.random(len(scene)) < 0.7]
    tgt = (part @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.01, part.shape)).astype(np.float32)
    res = register(src, tgt, voxel_size=0.4, n_hypotheses=20000)
    dt, dr = _errors(res.transformation, T)
    assert res.converged and dt < 0.02 and dr < 0.2
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src.astype(np.float64)))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt.astype(np.float64)))
    res_o3d = register(cloud, target, voxel_size=0.4, n_hypotheses=20000)
    assert _errors(res_o3d.transformation, T)[0] < 0.02


def test_auto_voxel_size_targets_a_point_count():
    pts = torch.from_numpy(_scene(30000, 5))
    voxel = registration_module.auto_voxel_size(pts, 4000)
    count = int(registration_module.subsample(pts, voxel, [len(pts)], "first")[1][0])
    assert abs(count - 4000) <= 0.05 * 4000


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("offset", [0.0, 5e6])
def test_box_extent_is_the_clouds_extent_bitwise(device, dtype, offset):
    """``register()`` sizes its voxel from the bounds it reads anyway (one host read less): the box diagonal from
    those bounds is the one ``auto_voxel_size`` computes from the cloud, near and far from the origin: bit for bit
    on the CPU (the same norm), to the dtype's rounding against CUDA's reduction."""
    from kdd_warp import _frame

    rng = np.random.default_rng(7)
    for n in (3, 500, 20000):
        pts = torch.tensor(rng.normal(0, 30, (n, 3)) * [1.0, 2.0, 0.1] + offset, dtype=dtype, device=device)
        extent = float((pts.max(0).values - pts.min(0).values).norm())  # auto_voxel_size's own
        box = registration_module._box_extent(*_frame.bounds(pts, "points"), dtype)
        if device == "cpu":
            assert box == extent
        else:
            assert box == pytest.approx(extent, rel=4 * torch.finfo(dtype).eps)


@pytest.mark.parametrize(("target", "depth", "offset"), [(4000, 4, 0.0), (1500, 1, 0.0), (900, 3, 5e6)])
def test_auto_voxel_size_is_the_one_size_a_step_bisection(device, monkeypatch, target, depth, offset):
    """The speculative bisection (``BISECTION_DEPTH`` steps counted a read) takes the same steps as one subsample
    a step: the same size, bitwise, whatever the depth, also 5e6 m from the origin; each count is the subsample's."""
    from kdd_warp.ops.subsample import voxel_counts

    pts = torch.from_numpy(_scene(30000, 5) + offset).to(device)
    monkeypatch.setitem(registration_module.BISECTION_DEPTH, pts.device.type, depth)
    n = pts.shape[0]
    extent = float((pts.max(0).values - pts.min(0).values).norm())
    lo, hi = math.log(extent * 1e-5), math.log(extent)
    for _ in range(registration_module.BISECTION_STEPS):  # the reference: one grid_subsample a step
        mid = 0.5 * (lo + hi)
        count = int(registration_module.subsample(pts, math.exp(mid), [n], "first")[1][0])
        assert voxel_counts(pts, [math.exp(mid)]) == [count]
        if abs(count - target) <= 0.05 * target:
            break
        lo, hi = (mid, hi) if count > target else (lo, mid)
    assert registration_module.auto_voxel_size(pts, target) == math.exp(mid)


def test_too_few_points_or_no_structure_give_identity(device):
    pts = torch.rand((2, 3), dtype=torch.float64, device=device)
    res = register(pts, pts)
    assert not res.converged and np.array_equal(res.transformation, np.eye(4))
    flat = torch.zeros((400, 3), dtype=torch.float64)
    flat[:, :2] = torch.rand((400, 2), generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    flat = flat.to(device)
    res = register(flat, flat + 1.0, voxel_size=0.05, n_hypotheses=2000)
    # an exact plane: every FPFH is the same histogram, so every source matches the lowest target and one pair is
    # mutual; too few for RANSAC, hence identity and not converged
    assert res.info["correspondences"] < 3
    assert not res.converged and np.array_equal(res.transformation, np.eye(4))


def test_descriptor_points_are_voxel_barycentres():
    """Source and target hold the same points in a different order: each voxel's points are ``c ± d`` for one fixed
    ``d``, the ``c − d`` first in the source and the ``c + d`` first in the target. Voxel barycentres (what
    register() describes and RANSAC aligns) are then the same in both clouds, so RANSAC on them is the identity to
    round-off with every correspondence an inlier; first points would be ``2d = 0.2 m`` apart (a translation or a
    0.25 m RMSE, as measured with first points)."""
    centres = np.random.default_rng(0).uniform([0, 0, 0], [20, 20, 4], (6000, 3))  # no planes: distinct FPFH
    d = np.array([0.1, 0.0, 0.0])
    src, tgt = np.concatenate([centres - d, centres + d]), np.concatenate([centres + d, centres - d])
    res = register(src, tgt, voxel_size=0.5, refine=False, n_hypotheses=5000, descriptor="fpfh")
    dt, dr = _errors(res.transformation, np.eye(4))
    assert res.converged and dt < 1e-6 and np.radians(dr) < 1e-6
    assert res.fitness > 0.99 and res.inlier_rmse < 1e-6


def test_bad_input_raises(device):
    pts = torch.rand((50, 3), device=device)
    with pytest.raises(ValueError, match="descriptor"):
        register(pts, pts, descriptor="shot")
    with pytest.raises(TypeError, match="source"):
        register([[0.0, 0.0, 0.0]], pts)
    with pytest.raises(TypeError, match="target"):
        register(pts, np.zeros((5, 3), dtype=np.int64))
    with pytest.raises(ValueError, match="target"):
        register(pts, pts[:, :2])
    with pytest.raises(ValueError, match="voxel_size"):
        register(pts, pts, voxel_size=-1.0)
    if device != "cpu":
        with pytest.raises(ValueError, match="target"):
            register(pts, pts.cpu())
        with pytest.raises(ValueError, match="source"):
            register(pts, pts, device="cpu")


def test_tckdd_hook(tmp_path, monkeypatch):
    """Without shipped weights "auto" is FPFH and "tckdd" is refused; with a weights file "tckdd" uses it, and "auto"
    on CUDA or with the file named (on a CPU "auto" stays FPFH: the network costs 10-20 s a LiDAR pair there)."""
    from kdd_warp.models import tckdd
    from kdd_warp.models.tckdd import TCKDD

    monkeypatch.setattr(tckdd, "WEIGHTS", tmp_path)
    src = _scene(6000, 6)
    with pytest.raises(ValueError, match="tckdd"):
        register(src, src, descriptor="tckdd")
    assert register(src, src, voxel_size=0.5, n_hypotheses=500, refine=False).info["descriptor"] == "fpfh"
    TCKDD(preset="kitti", width=0.0625).save(tmp_path / "tckdd_kitti.pt")
    assert register(src, src, voxel_size=0.5, n_hypotheses=500, refine=False).info["descriptor"] == "fpfh"
    monkeypatch.setattr(registration_module, "TCKDD_KEYPOINTS", 40)  # the 40 most salient points are matched
    for kwargs in ({"descriptor": "tckdd"}, {"weights": "tckdd_kitti.pt"}):
        res = register(src, src, n_hypotheses=500, refine=False, **kwargs)
        assert res.info["descriptor"] == "tckdd" and np.isfinite(res.transformation).all()
        assert 0 < res.info["correspondences"] <= 40
    if torch.cuda.is_available():
        res = register(src, src, n_hypotheses=500, refine=False, device="cuda")
        assert res.info["descriptor"] == "tckdd"


# --- real pairs (../shared/data) ------------------------------------------------------------------------------


# (translation tolerance m, rotation tolerance deg). match3d_pair: its reference is not at the point-to-plane
# optimum (Open3D's ICP started at the reference drifts 8.7 cm / 0.8° to a better-aligned pose), so there it is
# checked at the RANSAC level of agreement.
TOLERANCES = {
    "small_gicp_pair": (0.05, 0.5),
    "libpointmatcher_car_pair": (0.05, 0.5),
    "kitti00_pair": (0.05, 0.5),
    "pcl_room_scans": (0.05, 0.5),
    "match3d_pair": (0.15, 2.0),
}


@pytest.mark.data
@pytest.mark.parametrize("name", TOLERANCES)
def test_real_pairs_from_identity(device, name):
    max_t, max_r = TOLERANCES[name]
    source, target, reference = real_pairs.load(name)
    res = register(torch.from_numpy(source).to(device), torch.from_numpy(target).to(device))
    assert res.converged
    dt, dr = _errors(res.transformation, reference)
    assert dt < max_t and dr < max_r, (dt, dr, res.info)
