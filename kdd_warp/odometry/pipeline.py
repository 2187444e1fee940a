"""KDDOdometry: KISS-ICP-style scan-to-map LiDAR odometry with an optional keypoint RANSAC front-end.

``register_frame`` runs six steps per sweep: (1) range crop and constant-velocity deskew, (2) two-stage voxel
subsampling (α·v for the map, β·v for registration), (3) the adaptive threshold ``τ = 3σ`` and kernel
``σ/3``, (4) the initial guess — the constant-velocity prediction, or in ``"fpfh"`` mode a scan-to-scan
FPFH + RANSAC estimate when it agrees better with the map, (5) scan-to-map Geman-McClure ICP (plane pairs on
surfels, point pairs elsewhere), (6) the threshold, map and motion-model update.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from .._checks import check_points, check_tensor
from ..ops.icp import MIN_PAIRS, GaussNewtonResult, gauss_newton
from ..ops.subsample import subsample
from .config import OdometryConfig
from .deskew import deskew, normalise_timestamps
from .threshold import AdaptiveThreshold
from .voxel_map import VoxelHashMap


@dataclass
class FrameRecord:
    """What one ``register_frame`` call did.

    ``lost``: the frame could not be registered (empty/tiny scan, degenerate or failed ICP) and the pose is the
    constant-velocity prediction. ``guess``: ``"constant_velocity"`` or ``"ransac"``. ``inliers``: ICP pairs at
    the last iteration; ``ransac_inliers``: front-end inliers. ``scan``: the cropped, deskewed scan (sensor
    frame); ``keypoints``: the β·v points registered. ``timings``: seconds per stage.
    """

    index: int
    pose: np.ndarray
    lost: bool = False
    degenerate: bool = False
    guess: str = "constant_velocity"
    iterations: int = 0
    inliers: int = 0
    ransac_inliers: int = 0
    sigma: float = 0.0
    scan: torch.Tensor | None = None
    keypoints: torch.Tensor | None = None
    timings: dict[str, float] = field(default_factory=dict)


class KDDOdometry:
    """LiDAR odometry on ``device`` (``"cpu"`` or ``"cuda[:N]"``); see the module docstring.

    ``poses`` are the 4×4 float64 ``T_world_lidar`` at the end of each sweep (first frame = identity),
    ``frames`` the per-frame :class:`FrameRecord`, ``map`` the :class:`VoxelHashMap` (world frame).
    """

    def __init__(self, config: OdometryConfig | None = None, device: str | torch.device = "cpu"):
        self.config = OdometryConfig() if config is None else config
        if not isinstance(self.config, OdometryConfig):
            raise TypeError(f"config must be an OdometryConfig, got {type(self.config).__name__}")
        if self.config.mode == "tckdd":
            raise ValueError("mode 'tckdd' is not available yet: kdd_warp.models has no keypoint selection")
        self.device = torch.device(device)
        c = self.config
        self.map = VoxelHashMap(c.voxel_size, c.max_points_per_voxel, c.max_range, c.plane_tolerance,
                                c.min_point_distance, c.point_max_uncertainty, c.voxel_max_uncertainty, self.device)
        self.threshold = AdaptiveThreshold(c.initial_threshold, c.min_motion, c.max_range)
        self.reset()

    def reset(self) -> None:
        """Forget every frame: empty map, identity motion model."""
        self.map.clear()
        self.threshold.reset()
        self.poses: list[np.ndarray] = []
        self.frames: list[FrameRecord] = []
        self._delta = np.eye(4)
        self._previous_features: tuple[torch.Tensor, torch.Tensor] | None = None

    # -- inputs --------------------------------------------------------------------------------------------
    def _as_tensor(self, name: str, value, ndim: int) -> torch.Tensor:
        if type(value).__module__.startswith("open3d"):
            value = np.asarray(value.points)
        if isinstance(value, np.ndarray):
            if value.dtype.kind != "f":
                raise TypeError(f"{name} must hold floats, got {value.dtype}")
            value = torch.from_numpy(np.ascontiguousarray(value)).to(self.device)
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"{name} must be a torch tensor, numpy array or Open3D point cloud")
        if value.device.type != self.device.type or (self.device.index is not None
                                                     and value.device.index != self.device.index):
            raise ValueError(f"{name} is on {value.device} but the odometry runs on {self.device}")
        if ndim == 2:
            return check_points(name, value)
        return check_tensor(name, value, ndim=1)

    # -- steps ---------------------------------------------------------------------------------------------
    def _preprocess(self, points: torch.Tensor, stamps: torch.Tensor | None) -> torch.Tensor:
        """Step 1: keep ranges within ``[min_range, max_range]``; deskew with the last sweep's motion."""
        r = points.norm(dim=1)
        keep = (r >= self.config.min_range) & (r <= self.config.max_range)
        points = points[keep]
        if stamps is not None and self.config.deskew and points.shape[0]:
            points = deskew(points, normalise_timestamps(stamps)[keep], self._delta)
        return points

    def _voxelize(self, scan: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Step 2: α·v first-point subsample for the map, β·v of that for registration."""
        v = self.config.voxel_size
        n = scan.shape[0]
        frame = subsample(scan, self.config.alpha * v, [n], "first")[0] if n else scan
        source = subsample(frame, self.config.beta * v, [frame.shape[0]], "first")[0] if n else scan
        return frame, source.float().contiguous()

    def _ransac_guess(self, source: torch.Tensor, prediction: np.ndarray, record: FrameRecord) -> np.ndarray | None:
        """Step 4 (``"fpfh"``): scan-to-scan FPFH + RANSAC, as a world pose guess (None when it fails)."""
        from ..ops.fpfh import fpfh
        from ..ops.matching import match_descriptors
        from ..ops.normals import estimate_normals
        from ..ops.ransac import ransac_register

        c = self.config
        normals = estimate_normals(source, radius=c.fpfh_normal_radius).normals
        features = fpfh(source, normals, c.fpfh_radius, c.fpfh_max_neighbors)
        previous, self._previous_features = self._previous_features, (source, features)
        if previous is None:
            return None
        pairs = match_descriptors(features, previous[1], mutual=True)
        if pairs.shape[0] < c.ransac_min_inliers:
            return None
        result = ransac_register(source, previous[0], pairs, n_hypotheses=c.ransac_hypotheses,
                                 inlier_threshold=c.ransac_inlier_threshold)
        record.ransac_inliers = int(result.inliers.shape[0])
        if not result.converged or record.ransac_inliers < c.ransac_min_inliers:
            return None
        return self.poses[-1] @ result.transformation

    def register_frame(self, points, timestamps=None) -> np.ndarray:
        """Register one sweep and return its pose.

        Args:
            points: ``[N, 3]`` float32/float64 sensor-frame points: a torch tensor on the odometry's device, a
                numpy array, or an Open3D point cloud.
            timestamps: optional ``[N]`` per-point times, sweep fractions in ``[0, 1]`` or seconds (see
                :func:`~kdd_warp.odometry.deskew.normalise_timestamps`); they enable deskewing.

        Returns:
            4×4 float64 ``T_world_lidar`` at the end of the sweep. An empty, tiny or degenerate scan keeps the
            constant-velocity prediction and is flagged in ``frames[-1]``.
        """
        c = self.config
        t0 = time.perf_counter()
        points = self._as_tensor("points", points, 2)
        stamps = None if timestamps is None else self._as_tensor("timestamps", timestamps, 1)
        if stamps is not None and stamps.shape[0] != points.shape[0]:
            raise ValueError(f"timestamps has {stamps.shape[0]} rows but points has {points.shape[0]}")
        last = self.poses[-1] if self.poses else np.eye(4)
        prediction = last @ self._delta
        record = FrameRecord(index=len(self.poses), pose=prediction, sigma=self.threshold.sigma)
        timings = record.timings

        scan = self._preprocess(points, stamps)  # 1. crop + deskew
        timings["preprocess"] = time.perf_counter() - t0
        t = time.perf_counter()
        frame, source = self._voxelize(scan)  # 2. two-stage voxel subsampling
        record.scan, record.keypoints = scan, source
        timings["voxelize"] = time.perf_counter() - t
        sigma = self.threshold.sigma  # 3. adaptive threshold
        tau, kernel = 3.0 * sigma, sigma / 3.0
        surfel_range = c.voxel_size if c.surfel_range is None else c.surfel_range

        def system(T: np.ndarray):
            return self.map.icp_system(source, T, tau, kernel, surfel_range)

        t = time.perf_counter()
        guess = prediction  # 4. initial guess
        if source.shape[0] >= c.min_points and c.mode == "fpfh":
            ransac = self._ransac_guess(source, prediction, record)
            if ransac is not None and not self.map.empty and system(ransac)[3] > system(prediction)[3]:
                guess, record.guess = ransac, "ransac"
        timings["front_end"] = time.perf_counter() - t

        t = time.perf_counter()
        pose = guess
        if source.shape[0] < c.min_points:  # 5. scan-to-map ICP
            record.lost = bool(self.poses)
        elif not self.map.empty:
            gn: GaussNewtonResult = gauss_newton(system, guess, c.max_iterations, c.tolerance)
            record.iterations, record.inliers, record.degenerate = gn.iterations, gn.pairs, gn.degenerate
            if gn.degenerate or gn.pairs < MIN_PAIRS:
                record.lost = True
                pose = prediction
            else:
                pose = gn.transform
        timings["icp"] = time.perf_counter() - t

        t = time.perf_counter()
        if not record.lost:  # 6. update the threshold, the map and the motion model
            self.threshold.update(np.linalg.inv(guess) @ pose)
            self.map.update(frame, pose)
            self._delta = np.linalg.inv(last) @ pose if self.poses else np.eye(4)
        timings["update"] = time.perf_counter() - t
        timings["total"] = time.perf_counter() - t0
        record.pose = pose
        self.poses.append(pose)
        self.frames.append(record)
        return pose
