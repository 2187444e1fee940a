"""The bootstrap: the first sweeps registered scan-to-scan, sweep 0 deskewed again once the first motion is known."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from ..ops.icp import icp
from ..ops.normals import normals_within
from ..structures.gauss_newton import MIN_PAIRS
from ..structures.sweep import ScanPreprocessor, SweepClouds
from ..structures.voxel_map import VoxelHashMap
from .config import ICPConfig

NORMAL_NEIGHBORS = 20  # normals of the previous sweep: from this many neighbours within v


class BootstrapRegistration(NamedTuple):
    """One bootstrap registration: ``motion`` ``T_previous_current`` (None: failed), the sweep's ``clouds`` (deskewed
    again at frame 1 with timestamps), ``first_sweep`` (then: sweep 0's α·v points deskewed with the first motion,
    the map's new content; else None), and the last ICP run's ``iterations``, ``inliers`` and ``degenerate``."""

    motion: np.ndarray | None
    clouds: SweepClouds
    first_sweep: torch.Tensor | None
    iterations: int
    inliers: int
    degenerate: bool


class Bootstrap:
    """Frames 1 to ``frames``: point-to-plane ICP of the sweep's α·v points onto the previous sweep's
    (normals within v). A map of one to three sweeps would bias scan-to-map point pairs toward zero motion (the
    rings of a spinning LiDAR move with it), and the first step has no motion prior.

    Sweep 0 has no motion to deskew it with: at frame 1 with timestamps, once the first motion is found, sweeps 0 and
    1 are deskewed with it and registered again, and the map is rebuilt from the deskewed sweep 0
    (:meth:`restart_map`), so no distorted sweep stays in the map.
    """

    def __init__(self, frames: int, icp: ICPConfig, voxel_size: float, preprocess: ScanPreprocessor):
        self.frames = frames
        self.voxel_size = voxel_size
        self.max_iterations, self.tolerance = icp.max_iterations, icp.tolerance
        self.preprocess = preprocess
        self.reset()

    def reset(self) -> None:
        self._target: torch.Tensor | None = None  # the last sweep's α·v points, while bootstrapping
        self._sweep0: tuple[torch.Tensor, torch.Tensor] | None = None  # raw points and timestamps of sweep 0

    @property
    def ready(self) -> bool:
        """Whether a previous sweep is there to register onto."""
        return self._target is not None

    def register(self, points: torch.Tensor, stamps: torch.Tensor | None, guess: np.ndarray, clouds: SweepClouds,
                 first_motion: bool) -> BootstrapRegistration:
        """Register ``clouds`` (of the raw ``points``/``stamps``) onto the previous sweep from the relative
        ``guess``; for the ``first_motion`` with timestamps, deskew sweeps 0 and 1 with the motion found and register
        again."""
        motion, stats = self._scan_to_scan(clouds.frame, self._target, guess)
        first_sweep = None
        if motion is not None and first_motion and stamps is not None and self._sweep0 is not None:
            first_sweep = self.preprocess(*self._sweep0, motion).frame
            clouds = self.preprocess(points, stamps, motion)
            again, stats = self._scan_to_scan(clouds.frame, first_sweep, motion)
            motion = motion if again is None else again
        return BootstrapRegistration(motion, clouds, first_sweep, *stats)

    def remember(self, points: torch.Tensor, stamps: torch.Tensor | None, clouds: SweepClouds, start: bool,
                 target: bool) -> None:
        """After a sweep: keep the ``start`` sweep's (frame 0's) raw points and timestamps, to deskew it again at
        frame 1, and the sweep's α·v points as the next ``target`` while bootstrapping."""
        self._sweep0 = (points.clone(), stamps.clone()) if start and stamps is not None else None
        self._target = clouds.frame if target else None

    @staticmethod
    def restart_map(voxel_map: VoxelHashMap, first_sweep: torch.Tensor, pose: np.ndarray) -> None:
        """The map of frame 1: sweep 0 deskewed with the first motion, at sweep 0's ``pose``."""
        voxel_map.clear()
        voxel_map.integrate(first_sweep, pose)

    def _scan_to_scan(self, frame: torch.Tensor, target: torch.Tensor,
                      guess: np.ndarray) -> tuple[np.ndarray | None, tuple[int, int, bool]]:
        """The relative motion of ``frame`` onto ``target`` from ``guess`` (None when degenerate or with too few
        pairs) and the run's (iterations, inliers, degenerate)."""
        v = self.voxel_size
        normals = normals_within(target, v, NORMAL_NEIGHBORS)
        result = icp(frame, target, guess, v, v / 3.0, self.max_iterations, self.tolerance, normals)
        stats = (result.info["iterations"], int(result.inliers.shape[0]), result.info["degenerate"])
        failed = stats[2] or stats[1] < MIN_PAIRS
        return (None if failed else result.transformation), stats
