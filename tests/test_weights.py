"""The shipped TCKDD checkpoint(s) in ``kdd_warp/models/weights``: size, storage, parameters, outputs."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from kdd_warp.datasets.synthetic import SyntheticScene, simulate_scan
from kdd_warp.models.tckdd import FORMAT, TCKDD, WEIGHTS
from kdd_warp.registration import register

SHIPPED = sorted(WEIGHTS.glob("*.pt"))
MAX_BYTES = 8 * 2**20
MAX_PARAMETERS = 4_000_000


@pytest.fixture(scope="module")
def scan() -> np.ndarray:
    """A small synthetic 64-ring sweep, ``[N, 3]`` float32."""
    scene = SyntheticScene(seed=3, n_frames=1)
    pose = scene.trajectory.poses(scene.frame_time(np.arange(1)))[0]
    return simulate_scan(scene, pose, n_azimuth=200, range_noise=0.01).points


def test_a_checkpoint_is_shipped():
    assert SHIPPED, f"no TCKDD weights in {WEIGHTS}"


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_checkpoint_file(path):
    assert path.stat().st_size <= MAX_BYTES
    blob = torch.load(path, map_location="cpu", weights_only=True)
    assert blob["format"] == FORMAT
    floats = {k: v for k, v in blob["state_dict"].items() if v.is_floating_point()}
    learned = {k: v for k, v in floats.items() if not k.endswith("kernel_points")}
    assert learned and all(v.dtype == torch.float16 for v in learned.values())
    assert all(v.dtype == torch.float32 for k, v in floats.items() if k.endswith("kernel_points"))
    model = TCKDD.load(path)
    assert model.config == {"rotations": 1, **blob["config"]} and model.config["preset"] == "kitti"
    assert sum(p.numel() for p in model.parameters()) <= MAX_PARAMETERS
    assert all(p.dtype == torch.float32 and torch.isfinite(p).all() for p in model.parameters())
    facts = json.loads(path.with_suffix(".json").read_text())
    assert {"rotations": 1, **facts["config"]} == model.config and facts["bytes"] == path.stat().st_size


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_checkpoint_describes_a_scan(path, scan, device):
    points = torch.from_numpy(scan).to(device)
    model = TCKDD.load(path, map_location=device).eval()
    with torch.no_grad():
        level0, descriptors, saliency = model(points)
    assert level0.device == descriptors.device == points.device
    assert descriptors.shape == (level0.shape[0], 32) and level0.shape[0] > 1000
    assert torch.isfinite(descriptors).all() and torch.isfinite(saliency).all() and (saliency > 0).all()
    torch.testing.assert_close(descriptors.norm(dim=1), torch.ones(level0.shape[0], device=device))
    # not collapsed: distinct points get distinct descriptors (mean distance 0.39 for the shipped weights,
    # 0 for a constant output) and the saliency varies over the scan
    assert torch.cdist(descriptors[::2][:2000], descriptors[1::2][:2000]).mean() > 0.1 and saliency.std() > 0.01


def test_register_with_named_weights(scan, device):
    """A shipped checkpoint is used by register() when named; a missing name is refused."""
    points = torch.from_numpy(scan).to(device)
    res = register(points, points, descriptor="tckdd", voxel_size=1.0, weights=SHIPPED[0].name, n_hypotheses=2000,
                   refine=False)
    assert res.info["descriptor"] == "tckdd" and res.converged
    assert np.abs(res.transformation - np.eye(4)).max() < 0.05
    with pytest.raises(FileNotFoundError, match="no_such_weights.pt"):
        register(points, points, descriptor="tckdd", weights="no_such_weights.pt")
    with pytest.raises(ValueError, match="weights"):
        register(points, points, descriptor="fpfh", weights=SHIPPED[0].name)


def test_default_odometry_follows_through_a_dropout():
    """An alley at 9.5 m/s loses six sweeps (5.6 m): the default odometry (the shipped TCKDD front-end) stays
    within 0.2 m of the truth through the gap, while the constant-velocity prediction alone is left metres behind
    (so the scenario needs the front-end)."""
    from kdd_warp.odometry.config import OdometryConfig
    from kdd_warp.odometry.pipeline import KDDOdometry

    n = 16
    scene = SyntheticScene(seed=101, n_frames=n, speed=9.5, road_half_width=2.3, building_setback=(0.3, 1.5))
    world = scene.trajectory.poses(scene.frame_time(np.arange(n)))
    kept = [0, 1, 2, 3, 4, 5, 12, 13, 14, 15]
    errors = {}
    for mode in ("auto", "icp"):
        odo = KDDOdometry(OdometryConfig(mode=mode))
        for i in kept:
            odo.register_frame(simulate_scan(scene, world[i], None, 1000, 0.01, seed=i, sensor="hdl64").points)
        errors[odo.mode] = [float(np.linalg.norm((np.linalg.inv(world[0] @ p) @ world[i])[:3, 3]))
                                   for i, p in zip(kept, odo.poses, strict=True)]
    assert "tckdd" in errors and max(errors["tckdd"]) < 0.2, errors
    assert min(errors["icp"][6:]) > 1.0, errors
