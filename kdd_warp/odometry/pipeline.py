"""KDDOdometry: KISS-ICP-style scan-to-map LiDAR odometry with a keypoint RANSAC front-end for the sweeps that the
constant-velocity prediction does not explain.

``register_frame`` runs the steps of KISS-ICP's ``register_frame`` over small parts, each its own module:

1. crop and deskew the sweep with the motion model (:class:`~.motion.ConstantVelocity`) and
2. subsample it at α·v (map points) and β·v (registration points), one fused Warp pass (:mod:`.preprocess`);
3. the adaptive threshold: correspondence distance ``3σ``, Geman-McClure kernel scale ``σ`` (:mod:`.threshold`);
4. the initial guess: the constant-velocity prediction, or the front-end's scan-to-scan motion (FPFH or TCKDD +
   RANSAC, :mod:`.frontend`) where :class:`~.guess.GuessValidation` prefers it by its map support;
5. the registration: frames 1 to ``bootstrap_frames`` scan-to-scan onto the previous sweep
   (:class:`~.bootstrap.Bootstrap`), later scan-to-map ICP on the voxel map (plane pairs on surfels, point pairs
   elsewhere); its verdict: a registration in doubt makes the front-end guess too (``front_end_schedule="doubt"``,
   the default; ``"always"`` runs the front-end first on every sweep), and a sweep that neither explains is
   flagged ``unexplained``;
6. the update of the threshold, the map (:class:`~.voxel_map.VoxelHashMap`) and the motion model, for registered,
   explained sweeps.

Poses are KITTI-style ``T_world_lidar`` at the end of each sweep; deskew moves every point to the end-of-sweep frame
with the previous sweep's motion. The first motion has no prior: in every mode a front-end guesses it (FPFH unless
the mode's front-end runs on every sweep; ``"icp"`` mode runs FPFH for frames 0 and 1 only).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from .._checks import as_points, as_tensor, check_device, check_tensor
from ..structures.gauss_newton import MIN_PAIRS, DeviceGaussNewton
from ..structures.sweep import ScanPreprocessor, SweepClouds
from ..structures.voxel_map import VoxelHashMap
from .bootstrap import Bootstrap
from .config import OdometryConfig
from .frontend import FPFHFrontEnd, TCKDDFrontEnd
from .guess import GuessValidation
from .motion import ConstantVelocity
from .threshold import AdaptiveThreshold


@dataclass
class FrameRecord:
    """What one ``register_frame`` call did.

    ``lost``: the frame could not be registered (empty/tiny scan, degenerate or failed ICP) and the pose is the
    constant-velocity prediction; sweeps with fewer than ``min_points`` points before the first one with enough are
    lost with the identity pose, and the odometry starts at that first usable sweep. ``unexplained``: neither the
    prediction nor the front-end explains the sweep's motion (its best support is below ``jump_support_ratio`` × the
    recent median; after such a sweep, below ``doubt_support_ratio`` × it): the pose is the best-supported
    registration, kept out of the map and the motion model. ``guess``: ``"constant_velocity"`` or ``"ransac"`` (the
    front-end's motion was taken). ``front_end``: the front-ends that ran on this sweep (``""``, ``"fpfh"``,
    ``"tckdd"``, ``"fpfh+tckdd"``); ``doubt``: the constant-velocity registration was in doubt. ``support``: share
    of the registration points within ``guess_support_radius`` of the map at the chosen pose (before the update).
    ``inliers``: ICP pairs at the last iteration; ``ransac_inliers``: front-end inliers. ``scan``: the cropped,
    deskewed scan (sensor frame); ``keypoints``: the β·v points registered (both kept for the latest frame only,
    None on older records). ``timings``: seconds per stage.
    """

    index: int
    pose: np.ndarray
    lost: bool = False
    unexplained: bool = False
    degenerate: bool = False
    guess: str = "constant_velocity"
    front_end: str = ""
    doubt: bool = False
    support: float = 0.0
    iterations: int = 0
    inliers: int = 0
    ransac_inliers: int = 0
    sigma: float = 0.0
    scan: torch.Tensor | None = None
    keypoints: torch.Tensor | None = None
    timings: dict[str, float] = field(default_factory=dict)


@dataclass
class _Registration:
    """One candidate registration of a sweep: from ``start`` to ``pose`` (None: failed), the clouds it used, its
    support share, the ICP summary, and at frame 1 with timestamps the deskewed sweep 0 the map is rebuilt from
    when it is taken."""

    start: np.ndarray
    pose: np.ndarray | None
    clouds: SweepClouds
    support: float = 0.0
    iterations: int = 0
    inliers: int = 0
    degenerate: bool = False
    first_sweep: torch.Tensor | None = None


class KDDOdometry:
    """LiDAR odometry on ``device`` (``"cpu"`` or ``"cuda[:N]"``); see the module docstring.

    ``poses`` are the 4×4 float64 ``T_world_lidar`` at the end of each sweep (first frame = identity),
    ``frames`` the per-frame :class:`FrameRecord`, ``map`` the :class:`VoxelHashMap` (world coordinates at its
    interface; it stores and registers in a local frame that follows the sensor). Its parts: ``preprocess``,
    ``threshold``, ``motion``, ``front_end`` (and ``first_front_end``, the first motion's), ``validation``,
    ``bootstrap``, ``map``.
    """

    def __init__(self, config: OdometryConfig | None = None, device: str | torch.device = "cpu"):
        self.config = OdometryConfig() if config is None else config
        if not isinstance(self.config, OdometryConfig):
            raise TypeError(f"config must be an OdometryConfig, got {type(self.config).__name__}")
        self.device = check_device("device", device)
        c = self.config
        self.map = VoxelHashMap(voxel_size=c.voxel_size, max_points_per_voxel=c.max_points_per_voxel,
                                max_range=c.max_range, plane_tolerance=c.plane_tolerance,
                                min_point_distance=c.min_point_distance, point_max_uncertainty=c.point_max_uncertainty,
                                voxel_max_uncertainty=c.voxel_max_uncertainty, device=self.device,
                                surfel_min_points=c.surfel_min_points)
        self.threshold = AdaptiveThreshold(initial_threshold=c.initial_threshold, min_motion=c.min_motion,
                                           max_range=c.max_range)
        self.preprocess = ScanPreprocessor(min_range=c.min_range, max_range=c.max_range,
                                           voxel_a=c.alpha * c.voxel_size, voxel_b=c.beta * c.voxel_size,
                                           device=self.device)
        self.motion = ConstantVelocity()
        self.validation = GuessValidation(c)
        self.bootstrap = Bootstrap(c, self.preprocess)
        self.front_end = TCKDDFrontEnd(c, self.device) if c.mode == "tckdd" else FPFHFrontEnd(c)
        # the first motion (no velocity yet) is guessed by FPFH unless the network runs on every sweep anyway
        cheap_start = c.mode == "tckdd" and c.front_end_schedule == "doubt"
        self.first_front_end = FPFHFrontEnd(c) if cheap_start else self.front_end
        self._gauss_newton = DeviceGaussNewton(self.device)  # solve and update on the device, buffers reused
        self.reset()

    def reset(self) -> None:
        """Forget every frame: empty map, identity motion model."""
        self.map.clear()
        for part in (self.threshold, self.motion, self.validation, self.bootstrap, self.front_end,
                     self.first_front_end):
            part.reset()
        self.poses: list[np.ndarray] = []
        self.frames: list[FrameRecord] = []
        self._skipped = 0  # sweeps before the first with enough points: lost, identity pose, not the odometry's frames

    @property
    def _started(self) -> int:
        """The odometry's own frame count: frames since the first sweep with ``min_points`` points."""
        return len(self.poses) - self._skipped

    def front_end_summary(self) -> dict:
        """What ran so far (``summary.json`` and the CLI): the resolved ``mode`` and ``schedule``, per front-end the
        sweeps it ran on, the front-end guesses taken, the sweeps in doubt, and the unexplained and lost frames."""
        runs: dict[str, int] = {}
        for record in self.frames:
            for name in filter(None, record.front_end.split("+")):
                runs[name] = runs.get(name, 0) + 1
        return {"mode": self.config.mode, "schedule": self.config.front_end_schedule, "runs": runs,
                "guesses_taken": sum(r.guess == "ransac" for r in self.frames),
                "doubts": sum(r.doubt for r in self.frames),
                "unexplained": [r.index for r in self.frames if r.unexplained],
                "lost": [r.index for r in self.frames if r.lost]}

    def register_frame(self, points, timestamps=None) -> np.ndarray:
        """Register one sweep and return its pose (on the CPU with ``config.torch_threads`` torch threads).

        Args:
            points: ``[N, 3]`` float32/float64 sensor-frame points: a torch tensor on the odometry's device, a
                numpy array, or an Open3D point cloud.
            timestamps: optional ``[N]`` per-point times, sweep fractions in ``[0, 1]`` (1 = end of the sweep) or
                seconds (rescaled by their own range); they enable deskewing.

        Returns:
            4×4 float64 ``T_world_lidar`` at the end of the sweep. An empty, tiny or degenerate scan keeps the
            constant-velocity prediction (identity before the first usable sweep, which starts the odometry) and is
            flagged ``lost`` in ``frames[-1]``.
        """
        threads = self.config.torch_threads
        if self.device.type != "cpu" or threads is None or threads == torch.get_num_threads():
            return self._register(points, timestamps)
        saved = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            return self._register(points, timestamps)
        finally:
            torch.set_num_threads(saved)

    def _register(self, points, timestamps) -> np.ndarray:
        t0 = time.perf_counter()
        points, stamps = self._inputs(points, timestamps)
        frame = self._started
        last = self.poses[-1] if self.poses else np.eye(4)
        prediction = self.motion.predict(last)
        record = FrameRecord(index=len(self.poses), pose=prediction, sigma=self.threshold.sigma)
        timings = record.timings

        # 1.-2. crop, deskew with the motion model, subsample (α·v: map points, β·v: registration points)
        clouds = self.preprocess(points, stamps, self.motion.delta)
        timings["preprocess"] = time.perf_counter() - t0

        t = time.perf_counter()
        best = None
        if clouds.source.shape[0] >= self.config.min_points:
            self._observe(clouds, frame)
            # 3.-5. the threshold, the guess, the registration and its verdict (doubt, unexplained)
            best = self._track(points, stamps, clouds, prediction, record)
            if best.clouds is not clouds:  # deskewed again: the front-end keeps the sweep as registered
                self.front_end.replace(best.clouds)
                clouds = best.clouds
        record.lost = best is None or best.pose is None
        pose = prediction if record.lost else best.pose
        if not record.lost and best.first_sweep is not None:  # frame 1: the map of the deskewed sweep 0
            self.bootstrap.restart_map(self.map, best.first_sweep)
        self.bootstrap.remember(frame, points, stamps, clouds, registered=not record.lost)
        timings["icp"] = time.perf_counter() - t - timings.get("front_end", 0.0)

        t = time.perf_counter()
        if not record.lost and not record.unexplained:
            # 6. update the threshold, the map and the motion model
            self.threshold.update(np.linalg.inv(best.start) @ pose)
            self.map.update_unchecked(clouds.frame, pose, self._uncertainty(clouds.frame))
            self.motion.update(last, pose, corrected=record.guess == "ransac" and frame > 1)
        timings["update"] = time.perf_counter() - t
        timings["total"] = time.perf_counter() - t0
        self._append(record, pose, clouds, skipped=best is None and not frame)
        return pose

    # -- steps ---------------------------------------------------------------------------------------------
    def _inputs(self, points, timestamps) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The sweep's points and timestamps as tensors on the device (timestamps None without deskew)."""
        points = as_points("points", points, self.device)
        if timestamps is None:
            return points, None
        stamps = check_tensor("timestamps", as_tensor("timestamps", timestamps, self.device), ndim=1)
        if stamps.shape[0] != points.shape[0]:
            raise ValueError(f"timestamps has {stamps.shape[0]} rows but points has {points.shape[0]}")
        return points, stamps if self.config.deskew else None

    def _observe(self, clouds: SweepClouds, frame: int) -> None:
        """Front-ends see every usable sweep (they describe one only when asked for a motion)."""
        self.front_end.observe(clouds)
        if self.first_front_end is not self.front_end and frame <= 1:
            self.first_front_end.observe(clouds)

    def _track(self, points: torch.Tensor, stamps: torch.Tensor | None, clouds: SweepClouds, prediction: np.ndarray,
               record: FrameRecord) -> _Registration:
        """Steps 4-5: the guess, the registration and its verdict. The front-end guesses first on every sweep with
        the ``"always"`` schedule and for the first motion (frame 1); otherwise the constant-velocity registration
        is judged and, in doubt, the front-end's motion is registered too and the better-supported one kept."""
        frame = self._started
        early = self._early_front_end(frame)
        record.timings["front_end"] = 0.0
        guess, guessed = prediction, clouds
        if early is not None:  # 4. the front-end's guess, validated against the prediction
            guess, guessed = self._guess(early, points, stamps, clouds, prediction, record)
        best = self._register_from(points, stamps, guess, guessed)  # 5. the registration
        judged = self.config.mode != "icp" and frame and early is not self.front_end
        if judged and self.validation.in_doubt(best.start, best.pose, best.support,
                                               first_guess_taken=record.guess == "ransac"):
            best = self._second_opinion(best, points, stamps, clouds, prediction, record)
        record.unexplained = self.validation.settle(None if best.pose is None else best.support, frame)
        record.iterations, record.inliers, record.degenerate = best.iterations, best.inliers, best.degenerate
        record.support = best.support
        return best

    def _early_front_end(self, frame: int):
        """The front-end that guesses before the registration: the first motion's at frame 1, the mode's on every
        sweep with the ``"always"`` schedule; None otherwise (the constant-velocity prediction goes first)."""
        if frame == 1:
            return self.first_front_end
        if self.config.mode != "icp" and self.config.front_end_schedule == "always":
            return self.front_end
        return None

    def _second_opinion(self, best: _Registration, points: torch.Tensor, stamps: torch.Tensor | None,
                        clouds: SweepClouds, prediction: np.ndarray, record: FrameRecord) -> _Registration:
        """A registration in doubt: the mode's front-end guesses, and a taken guess is registered too; the
        better-supported registration is kept (``record.guess`` says which)."""
        record.doubt = True
        taken = record.guess
        guess, guessed = self._guess(self.front_end, points, stamps, clouds, prediction, record)
        if record.guess != "ransac" or taken == "ransac":
            return best
        other = self._register_from(points, stamps, guess, guessed)
        if other.pose is not None and (best.pose is None or other.support > best.support):
            return other
        record.guess = taken
        return best

    def _guess(self, front_end, points: torch.Tensor, stamps: torch.Tensor | None, clouds: SweepClouds,
               prediction: np.ndarray, record: FrameRecord) -> tuple[np.ndarray, SweepClouds]:
        """Step 4: ``front_end``'s motion and the sweep deskewed with it, when :meth:`GuessValidation.prefers` it
        by the support of the registration points within ``guess_support_radius`` of the map; else the
        prediction and the sweep's ``clouds``. Its time adds to ``record.timings["front_end"]``."""
        record.front_end = "+".join(filter(None, (record.front_end, front_end.name)))
        t = time.perf_counter()
        guess = self._validated_guess(front_end, points, stamps, clouds, prediction, record)
        record.timings["front_end"] += time.perf_counter() - t
        return guess

    def _validated_guess(self, front_end, points: torch.Tensor, stamps: torch.Tensor | None, clouds: SweepClouds,
                         prediction: np.ndarray, record: FrameRecord) -> tuple[np.ndarray, SweepClouds]:
        motion, record.ransac_inliers = front_end.motion()
        if motion is None:
            return prediction, clouds
        candidate = self.poses[-1] @ motion
        first_motion = self._started == 1  # no motion model to beat; the bootstrap deskews sweeps 0 and 1 itself
        moved = clouds if first_motion or stamps is None else self.preprocess(points, stamps, motion)
        radius = self.config.guess_support_radius
        if self.validation.prefers(self.map.support(moved.source, candidate, radius),
                                   self.map.support(clouds.source, prediction, radius), first_motion):
            record.guess = "ransac"
            return candidate, moved
        return prediction, clouds

    def _register_from(self, points: torch.Tensor, stamps: torch.Tensor | None, guess: np.ndarray,
                       clouds: SweepClouds) -> _Registration:
        """Step 5 from ``guess``: the bootstrap (frames 1 to ``bootstrap_frames``), else scan-to-map ICP; frame 0
        (empty map) keeps the guess. Its support share is measured on the map as it is."""
        registration = _Registration(guess, guess, clouds)
        frame = self._started
        if self.bootstrap.applies(frame):
            last = self.poses[-1]
            found = self.bootstrap.register(frame, points, stamps, np.linalg.inv(last) @ guess, clouds)
            registration.pose = None if found.motion is None else last @ found.motion
            registration.clouds, registration.first_sweep = found.clouds, found.first_sweep
            registration.iterations, registration.inliers = found.iterations, found.inliers
            registration.degenerate = found.degenerate
        elif not self.map.empty:
            registration.pose = self._scan_to_map(clouds.source, guess, registration)
        else:
            return registration
        registration.support = self._share(registration)
        return registration

    def _scan_to_map(self, source: torch.Tensor, guess: np.ndarray, record: _Registration) -> np.ndarray | None:
        """Scan-to-map ICP from ``guess`` at the adaptive threshold's distance and kernel scale; None when
        degenerate or with fewer than ``MIN_PAIRS`` pairs."""
        c = self.config
        surfel_range = c.voxel_size if c.surfel_range is None else c.surfel_range
        cache = self.map.search_cache(source.shape[0])  # the map is fixed during the iterations
        system = self.map.icp_launcher(source, self._gauss_newton, self.threshold.max_distance,
                                       self.threshold.kernel_scale, surfel_range, cache)
        gn = self._gauss_newton.run(system, self.map.local_pose(guess), c.max_iterations, c.tolerance)
        record.iterations, record.inliers, record.degenerate = gn.iterations, gn.pairs, gn.degenerate
        return None if gn.degenerate or gn.pairs < MIN_PAIRS else self.map.world_pose(gn.transform)

    def _share(self, registration: _Registration) -> float:
        """Share of the registration points within ``guess_support_radius`` of the map at the pose."""
        source = registration.clouds.source
        if registration.pose is None or source.shape[0] == 0:
            return 0.0
        return self.map.support(source, registration.pose, self.config.guess_support_radius) / source.shape[0]

    def _uncertainty(self, frame: torch.Tensor) -> torch.Tensor | None:
        """The TCKDD saliency of the map points when a saliency gate is set (the network then describes every
        sweep); None otherwise (no gate: every point is admitted)."""
        c = self.config
        gated = c.mode == "tckdd" and min(c.point_max_uncertainty, c.voxel_max_uncertainty) < math.inf
        return self.front_end.uncertainty(frame) if gated else None

    def _append(self, record: FrameRecord, pose: np.ndarray, clouds: SweepClouds, skipped: bool) -> None:
        """Keep the frame's pose and record; only the latest record keeps its clouds (memory stays flat)."""
        record.pose, record.scan, record.keypoints = pose, clouds.scan, clouds.source
        if self.frames:
            self.frames[-1].scan = self.frames[-1].keypoints = None
        self.poses.append(pose)
        self.frames.append(record)
        self._skipped += skipped
