"""Generated drives with sharp turns (20–30° between sweeps, :class:`~kdd_warp.datasets.synthetic.FastTurns`),
motion-distorted, and the two odometries run on them: KDDOdometry and KISS-ICP 1.x (its defaults, deskewing with
the timestamps). Shared by tests/test_fast_turns.py and bench/fast_turns.py."""

from __future__ import annotations

import numpy as np
import torch

from kdd_warp.datasets.frame import Frame
from kdd_warp.datasets.synthetic import FastTurns, SyntheticScene, simulate_scan
from kdd_warp.odometry.config import OdometryConfig
from kdd_warp.odometry.pipeline import KDDOdometry

SPEED = 8.0  # m/s at 10 Hz


def drive(seed: int, n_frames: int, n_azimuth: int, device: str = "cpu", turns: FastTurns | None = None,
          distorted: bool = True, sweeps: int | None = None) -> tuple[list[Frame], np.ndarray]:
    """The first ``sweeps`` (default all) sweeps (1 cm range noise; ``distorted``: each column cast from its own
    pose) of an ``n_frames`` fast-turn drive (``FastTurns()`` by default) and their ground truth
    ``T_lidar0_lidar``."""
    scene = SyntheticScene(seed=seed, n_frames=n_frames, speed=SPEED, rate_hz=10.0,
                           fast_turns=FastTurns() if turns is None else turns)
    world = scene.trajectory.poses(scene.frame_time(np.arange(n_frames if sweeps is None else sweeps)))
    frames = [simulate_scan(scene, world[i], scene.sweep_poses(i, n_azimuth) if distorted else None, n_azimuth, 0.01,
                            seed=seed * 1000 + i, device=device) for i in range(world.shape[0])]
    return frames, np.linalg.inv(world[0]) @ world


def run_kdd(frames: list[Frame], config: OdometryConfig, device: str = "cpu", deskew: bool = True) -> KDDOdometry:
    """KDDOdometry over the sweeps, with their timestamps where ``deskew``."""
    odo = KDDOdometry(config, device=device)
    for f in frames:
        odo.register_frame(torch.from_numpy(f.points).to(device),
                           torch.from_numpy(f.timestamps).to(device) if deskew else None)
    return odo


def run_kiss(frames: list[Frame], deskew: bool = True) -> np.ndarray:
    """KISS-ICP's ``[T, 4, 4]`` poses at its defaults, deskewing with the timestamps where ``deskew``."""
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP

    config = load_config(None)
    config.data.deskew = deskew
    kiss = KissICP(config)
    poses = []
    for f in frames:
        kiss.register_frame(f.points.astype(np.float64), f.timestamps.astype(np.float64) if deskew else np.zeros(0))
        poses.append(kiss.last_pose.copy())
    return np.stack(poses)
