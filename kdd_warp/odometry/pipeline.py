"""KDDOdometry: KISS-ICP-style scan-to-map LiDAR odometry with a keypoint RANSAC front-end for the sweeps that the
constant-velocity prediction does not explain.

``register_frame`` reads as the algorithm, one call a step:

1. preprocess: crop the sweep, deskew it with the motion model's last motion, subsample it at α·v (map points) and
   β·v (registration points), one fused Warp pass (:class:`~kdd_warp.structures.sweep.ScanPreprocessor`);
2. predict: the constant-velocity pose (:class:`~.motion.ConstantVelocity`);
3. guess: the front-end policy (:class:`~.policy.FrontEndPolicy`) starts from the prediction, or from a
   front-end's scan-to-scan motion (FPFH or TCKDD + RANSAC, :mod:`.frontend`) for the first motion and with the
   ``"always"`` schedule, where its map support is higher;
4. register: frames 1 to ``bootstrap_frames`` scan-to-scan onto the previous sweep (:class:`~.bootstrap.Bootstrap`),
   later scan-to-map ICP on the voxel map (plane pairs on surfels, point pairs elsewhere) at the adaptive
   threshold's correspondence distance ``3σ`` and kernel scale ``σ`` (:mod:`.threshold`); a registration in doubt
   gets the front-end's second opinion, registered too, and the better-supported one is kept. A sweep sure to
   start scan-to-map from the prediction has that run launched right behind the preprocess pass, before the sweep's
   sizes are read: the host reads them and guesses while the run goes on (the same run, the same answers);
5. judge: lost (no registration: the prediction stands) or an unexplained jump (too little support);
6. update the map (:class:`~kdd_warp.structures.voxel_map.VoxelHashMap`), the threshold and the motion model, for
   registered, explained sweeps;
7. record the sweep's pose and :class:`FrameRecord`.

Poses are KITTI-style ``T_world_lidar`` at the end of each sweep. The world frame is the first usable sweep's
end-of-sweep frame moved by ``initial_pose`` (the identity by default: the world frame is the first sweep's).
The first motion has no prior: in every mode a front-end guesses it (FPFH unless the mode's front-end runs on every
sweep; ``"icp"`` mode runs FPFH for frames 0 and 1 only).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .. import _warp
from .._checks import as_points, as_tensor, check_device, check_tensor, check_transform
from .._timing import stage
from ..structures.gauss_newton import MIN_PAIRS, DeviceGaussNewton, GaussNewtonResult, PendingRun
from ..structures.sweep import ScanPreprocessor
from ..structures.voxel_map import ScanInputs, VoxelHashMap
from ..summary import FrontEndSummary
from .bootstrap import Bootstrap
from .config import OdometryConfig, resolve_schedule
from .context import Candidate, Guess, Phase, Sweep
from .frontend import FPFHFrontEnd, TCKDDFrontEnd
from .guess import GuessValidation
from .motion import ConstantVelocity
from .policy import FrontEndPolicy
from .threshold import AdaptiveThreshold


@dataclass
class FrameRecord:
    """What one ``register_frame`` call did.

    ``lost``: the frame could not be registered (empty/tiny scan, degenerate or failed ICP) and the pose is the
    constant-velocity prediction; sweeps with fewer than ``min_points`` points before the first one with enough are
    lost with the ``initial_pose``, and the odometry starts at that first usable sweep. ``unexplained``: neither the
    prediction nor the front-end explains the sweep's motion (its best support is below ``jump_support_ratio`` × the
    recent median; after such a sweep, below ``doubt_support_ratio`` × it): the pose is the best-supported
    registration, kept out of the map and the motion model. ``guess``: ``"constant_velocity"`` or ``"ransac"`` (the
    front-end's motion was taken). ``front_end``: the front-ends that ran on this sweep (``""``, ``"fpfh"``,
    ``"tckdd"``, ``"fpfh+tckdd"``); ``doubt``: the constant-velocity registration was in doubt. ``support``: share
    of the registration points within ``guess_support_radius`` of the map at the chosen pose (before the update).
    ``inliers``: ICP pairs at the last iteration; ``ransac_inliers``: front-end inliers. ``scan``: the cropped,
    deskewed scan (sensor frame); ``keypoints``: the β·v points registered (both kept for the latest frame only,
    None on older records). ``timings``: seconds per stage (``preprocess``, ``front_end``, ``icp``, ``update``,
    ``total``).
    """

    index: int
    pose: np.ndarray
    lost: bool = False
    unexplained: bool = False
    degenerate: bool = False
    guess: Guess = "constant_velocity"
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


class KDDOdometry:
    """LiDAR odometry on ``device`` (``"cpu"`` or ``"cuda[:N]"``); see the module docstring.

    ``poses`` are the 4×4 float64 ``T_world_lidar`` at the end of each sweep; the first usable sweep's pose is
    ``initial_pose`` (4×4, a rigid transform; default the identity, so the world frame is the first sweep's frame).
    ``frames`` holds the per-frame :class:`FrameRecord`, ``map`` the :class:`VoxelHashMap` (world coordinates at
    its interface; it stores and registers in a local frame that follows the sensor). Its parts: ``preprocess``,
    ``threshold``, ``motion``, ``policy`` (the front-ends and the guess validation), ``bootstrap``, ``map``.
    """

    def __init__(self, config: OdometryConfig | None = None, device: str | torch.device = "cpu",
                 initial_pose: np.ndarray | None = None):
        self.config = OdometryConfig() if config is None else config
        if not isinstance(self.config, OdometryConfig):
            raise TypeError(f"config must be an OdometryConfig, got {type(self.config).__name__}")
        self.device = check_device("device", device)
        self.initial_pose = np.eye(4) if initial_pose is None else check_transform("initial_pose", initial_pose)
        c = self.config
        self.mode = c.front_end.resolved_mode()
        if self.mode == "tckdd" and not Path(c.front_end.weights_path).is_file():
            raise ValueError(f"mode 'tckdd' needs a TCKDD checkpoint: {c.front_end.weights_path} does not exist")
        data, v = c.preprocessing, c.map.voxel_size
        self.map = VoxelHashMap(**dataclasses.asdict(c.map), max_range=data.max_range, device=self.device)
        self.threshold = AdaptiveThreshold(**dataclasses.asdict(c.threshold), max_range=data.max_range)
        self.preprocess = ScanPreprocessor(min_range=data.min_range, max_range=data.max_range, voxel_a=data.alpha * v,
                                           voxel_b=data.beta * v, device=self.device)
        self.motion = ConstantVelocity()
        self.bootstrap = Bootstrap(c.bootstrap.bootstrap_frames, c.icp, v, self.preprocess)
        front_end = None
        if self.mode == "tckdd":
            front_end = TCKDDFrontEnd(c.front_end, self.device, saliency_radius=2.0 * data.beta * v)
        elif self.mode == "fpfh":
            front_end = FPFHFrontEnd(c.front_end)
        self.schedule = resolve_schedule(c.front_end.front_end_schedule, self.mode, self.device.type)
        # the first motion (no velocity yet) is guessed by FPFH unless the mode's front-end runs on every sweep
        cheap_start = front_end is None or (self.mode == "tckdd" and self.schedule == "doubt")
        first_front_end = FPFHFrontEnd(c.front_end) if cheap_start else front_end
        self.policy = FrontEndPolicy(self.schedule, front_end, first_front_end,
                                     GuessValidation(c.validation), self.preprocess, self.map,
                                     c.validation.guess_support_radius)
        self._gauss_newton = DeviceGaussNewton(self.device)  # solve and update on the device, buffers reused
        self._scan = ScanInputs(self.device)  # the registration points and pair rule the captured ICP loop reads
        self.reset()

    def reset(self) -> None:
        """Forget every frame: empty map, identity motion model."""
        self.map.clear()
        for part in (self.threshold, self.motion, self.policy, self.bootstrap):
            part.reset()
        self.poses: list[np.ndarray] = []
        self.frames: list[FrameRecord] = []
        self._skipped = 0  # sweeps before the first usable one: lost, initial pose, not the odometry's frames

    def front_end_summary(self) -> FrontEndSummary:
        """What ran so far (``summary.json`` and the CLI): the resolved mode and schedule, per front-end the sweeps
        it ran on, the front-end guesses taken, the sweeps in doubt, and the unexplained and lost frames."""
        runs: dict[str, int] = {}
        for record in self.frames:
            for name in filter(None, record.front_end.split("+")):
                runs[name] = runs.get(name, 0) + 1
        return FrontEndSummary(self.mode, self.schedule, runs,
                               guesses_taken=sum(r.guess == "ransac" for r in self.frames),
                               doubts=sum(r.doubt for r in self.frames),
                               unexplained=[r.index for r in self.frames if r.unexplained],
                               lost=[r.index for r in self.frames if r.lost])

    def register_frame(self, points, timestamps=None) -> np.ndarray:
        """Register one sweep and return its pose (on the CPU with ``config.torch_threads`` torch threads).

        Args:
            points: ``[N, 3]`` float32/float64 sensor-frame points: a torch tensor on the odometry's device, a
                numpy array, or an Open3D point cloud.
            timestamps: optional ``[N]`` per-point times, sweep fractions in ``[0, 1]`` (1 = end of the sweep) or
                seconds (rescaled by their own range); they enable deskewing.

        Returns:
            4×4 float64 ``T_world_lidar`` at the end of the sweep. An empty, tiny or degenerate scan keeps the
            constant-velocity prediction (``initial_pose`` before the first usable sweep, which starts the
            odometry) and is flagged ``lost`` in ``frames[-1]``.
        """
        with self._torch_threads():
            sweep = self._begin(points, timestamps)  # the sweep on the device, its phase, the last pose
            with stage(sweep.timings, "total"), _warp.scoped(sweep.points):  # one stream switch for the sweep
                with stage(sweep.timings, "preprocess"):  # crop, deskew with the last motion, subsample at α·v, β·v
                    self.preprocess.queue(sweep.points, sweep.stamps, self.motion.delta)
                queued = self._queued_scan_to_map(sweep)  # the prediction's registration queued behind it, if sure
                with stage(sweep.timings, "preprocess"):
                    sweep.clouds = self.preprocess.collect()  # its sizes: the registration runs on meanwhile
                best = self._guess(sweep)  # the prediction, or a front-end's motion where preferred
                if best is not None:
                    best = self._register(sweep, best, queued)  # scan-to-scan while bootstrapping, else scan-to-map
                best, pose, lost, unexplained = self._settle(sweep, best)  # second opinion, judge
                with stage(sweep.timings, "update"):  # the bootstrap's target, threshold and motion model, the map
                    frame = self._update(sweep, best, pose, keep=not lost and not unexplained)
                    if frame is not None:
                        self.map.integrate(frame, pose, self._uncertainty(frame), later=True)
            return self._record(sweep, best, pose, lost, unexplained)

    # -- steps ---------------------------------------------------------------------------------------------
    @contextmanager
    def _torch_threads(self) -> Iterator[None]:
        """``config.torch_threads`` torch threads on the CPU for the block (None: torch's setting)."""
        threads, saved = self.config.run.torch_threads, torch.get_num_threads()
        if self.device.type != "cpu" or threads is None or threads == saved:
            yield
            return
        torch.set_num_threads(threads)
        try:
            yield
        finally:
            torch.set_num_threads(saved)

    def _begin(self, points, timestamps) -> Sweep:
        """The sweep's points and timestamps as tensors on the device (timestamps None without deskew), its
        :class:`~.context.Phase`, the last pose and the constant-velocity prediction."""
        points = as_points("points", points, self.device, finite=False)  # the preprocessor counts NaN and inf
        stamps = None
        if timestamps is not None:  # also the stamps it deskews with, in the same read
            stamps = check_tensor("timestamps", as_tensor("timestamps", timestamps, self.device), ndim=1,
                                  finite=not self.config.preprocessing.deskew)
            if stamps.shape[0] != points.shape[0]:
                raise ValueError(f"timestamps has {stamps.shape[0]} rows but points has {points.shape[0]}")
        return self._start(points, stamps)

    def _start(self, points: torch.Tensor, stamps: torch.Tensor | None) -> Sweep:
        """The :class:`~.context.Sweep` of checked ``points`` and ``stamps`` (dropped without deskew)."""
        last = self.poses[-1] if self.poses else self.initial_pose
        phase = Phase.of(len(self.poses) - self._skipped, self.config.bootstrap.bootstrap_frames)
        return Sweep(len(self.poses), phase, points, stamps if self.config.preprocessing.deskew else None, last,
                     self.motion.predict(last), self.threshold.sigma)

    def _guess(self, sweep: Sweep) -> Candidate | None:
        """For a usable sweep (at least ``min_points`` registration points), which the front-ends then observe, the
        first registration's start (:meth:`~.policy.FrontEndPolicy.guess`); None for another."""
        if sweep.clouds.source.shape[0] < self.config.preprocessing.min_points:
            return None
        self.policy.observe(sweep)
        return self.policy.guess(sweep)

    def _queued_scan_to_map(self, sweep: Sweep) -> PendingRun | None:
        """The scan-to-map run from the prediction on the queued sweep's registration points, where the sweep will
        surely start from it (scan-to-map, no early front-end, enough points to be usable): launched before the
        sweep's sizes are read, which it then runs behind while the host goes on. None for another sweep."""
        if (sweep.points.shape[0] < self.config.preprocessing.min_points or self._bootstraps(sweep)
                or self.policy.early(sweep) is not None):
            return None
        with stage(sweep.timings, "icp"):
            return self._launch_scan_to_map(sweep.prediction, None)

    def _bootstraps(self, sweep: Sweep) -> bool:
        """Whether the sweep registers scan-to-scan (frames 1 to ``bootstrap_frames``), not scan-to-map."""
        return sweep.phase.bootstrap and self.bootstrap.ready

    def _register(self, sweep: Sweep, candidate: Candidate, queued: PendingRun | None = None) -> Candidate:
        """Register ``candidate`` from its start: the bootstrap (frames 1 to ``bootstrap_frames``), else scan-to-map
        ICP (the ``queued`` run where it is the prediction's on all of its points); frame 0 (empty map) keeps the
        start. Its support share is measured on the map as it is."""
        with stage(sweep.timings, "icp"):
            if self._bootstraps(sweep):
                found = self.bootstrap.register(sweep.points, sweep.stamps, np.linalg.inv(sweep.last) @ candidate.start,
                                                candidate.clouds, sweep.phase.first_motion)
                candidate.pose = None if found.motion is None else sweep.last @ found.motion
                candidate.clouds, candidate.first_sweep = found.clouds, found.first_sweep
                candidate.iterations, candidate.inliers = found.iterations, found.inliers
                candidate.degenerate = found.degenerate
            else:  # its support counted in the same captured run
                summary = candidate.support, candidate.iterations, candidate.inliers, candidate.degenerate
                source = candidate.clouds.source
                taken = (queued is not None and candidate.start is sweep.prediction and candidate.clouds is sweep.clouds
                         and source.shape[0] <= self._scan.capacity)  # it loaded every point (capped at capacity)
                run = queued if taken else self._launch_scan_to_map(candidate.start, source)
                candidate.pose = self._icp_pose(candidate, self._finish(run))
                if candidate.pose is None and self.map.empty:  # no pairs on an empty map (frame 0): the start
                    # stands, as if no run had been made (the emptiness is read only when a run finds nothing)
                    candidate.support, candidate.iterations, candidate.inliers, candidate.degenerate = summary
                    candidate.pose = candidate.start
                return candidate
            candidate.support = self._share(candidate)
        return candidate

    def _launch_scan_to_map(self, start: np.ndarray, source: torch.Tensor | None) -> PendingRun:
        """Launch scan-to-map ICP of sensor-frame ``source`` (None: the queued sweep's registration points, on the
        device) from ``start`` at the adaptive threshold's distance and kernel scale, its support counted at the
        end; :meth:`_finish` reads it."""
        c = self.config.icp
        rules = (self.threshold.max_distance, self.threshold.kernel_scale,
                 self.config.map.voxel_size if c.surfel_range is None else c.surfel_range,
                 self.config.validation.guess_support_radius)
        if source is None:
            self._scan.load_rows(*self.preprocess.source_rows, *rules)
        else:
            self._scan.load(source, *rules)
        system = self.map.icp_launcher(self._scan, self._gauss_newton)  # the same buffers sweep after sweep:
        return self._gauss_newton.launch(system.launch, self.map.local_pose(start), c.max_iterations, c.tolerance,
                                         key=system.key, support=system.support,
                                         also_read=self.map.claims)  # the captured run replayed, the claims read

    def _finish(self, run: PendingRun) -> GaussNewtonResult:
        """A launched scan-to-map run's result (a wait), and with it the map's claims: its load check (the last
        insert left it for this read)."""
        gn = run.result()
        self.map.note_claims(gn.also_read[0])
        return gn

    def _icp_pose(self, candidate: Candidate, gn: GaussNewtonResult) -> np.ndarray | None:
        """The scan-to-map run ``gn``'s summary and support share (of a found pose) into ``candidate``, and its world
        pose (None when degenerate or with fewer than ``MIN_PAIRS`` pairs)."""
        candidate.iterations, candidate.inliers, candidate.degenerate = gn.iterations, gn.pairs, gn.degenerate
        found = not gn.degenerate and gn.pairs >= MIN_PAIRS
        points = candidate.clouds.source.shape[0]
        candidate.support = gn.support / points if found and points else 0.0
        return self.map.world_pose(gn.transform) if found else None

    def _share(self, candidate: Candidate) -> float:
        """Share of the registration points within ``guess_support_radius`` of the map at the pose."""
        source = candidate.clouds.source
        if candidate.pose is None or source.shape[0] == 0:
            return 0.0
        return self.map.support(source, candidate.pose, self.config.validation.guess_support_radius) / source.shape[0]

    def _settle(self, sweep: Sweep, best: Candidate | None) -> tuple[Candidate | None, np.ndarray, bool, bool]:
        """A registration in doubt gets the front-end's second opinion (the better-supported one is kept); then the
        judgement: ``(best, pose, lost, unexplained)``, lost when nothing registered (the prediction stands),
        unexplained for an unexplained jump."""
        if best is not None:
            best = self.policy.second_opinion(sweep, best, self._register)
            self.policy.replace(sweep, best)
        lost = best is None or best.pose is None
        unexplained = best is not None and self.policy.judge(sweep, best)
        return best, sweep.prediction if lost else best.pose, lost, unexplained

    def _update(self, sweep: Sweep, best: Candidate | None, pose: np.ndarray, keep: bool) -> torch.Tensor | None:
        """After a registration: at frame 1 the map of the deskewed sweep 0, the bootstrap's next target; for a
        registered, explained sweep (``keep``) the threshold and the motion model. Returns the sensor-frame points
        the map integrates at ``pose`` (``keep``), else None."""
        registered = best is not None and best.pose is not None
        if registered and best.first_sweep is not None:
            self.bootstrap.restart_map(self.map, best.first_sweep, sweep.last)
        clouds = sweep.clouds if best is None else best.clouds
        self.bootstrap.remember(sweep.points, sweep.stamps, clouds, start=sweep.phase.start,
                                target=registered and sweep.phase.target)
        if not keep:
            return None
        self.threshold.update(np.linalg.inv(best.start) @ pose)
        self.motion.update(sweep.last, pose, corrected=best.guess == "ransac" and sweep.phase.moving)
        return clouds.frame

    def _uncertainty(self, frame: torch.Tensor) -> torch.Tensor | None:
        """The TCKDD saliency of the map points when a saliency gate is set (the network then describes every
        sweep); None otherwise (no gate: every point is admitted)."""
        c = self.config.map
        gated = self.mode == "tckdd" and min(c.point_max_uncertainty, c.voxel_max_uncertainty) < math.inf
        return self.policy.front_end.uncertainty(frame) if gated else None

    def _record(self, sweep: Sweep, best: Candidate | None, pose: np.ndarray, lost: bool,
                unexplained: bool) -> np.ndarray:
        """Keep the sweep's pose and its :class:`FrameRecord`; only the latest record keeps its clouds (memory stays
        flat). A sweep before the first usable one is skipped: it does not count as the odometry's frame."""
        ran = best if best is not None else Candidate("constant_velocity", sweep.prediction, sweep.clouds)
        clouds = ran.clouds
        record = FrameRecord(index=sweep.index, pose=pose, lost=lost, unexplained=unexplained,
                             degenerate=ran.degenerate, guess=ran.guess, front_end=sweep.front_end,
                             doubt=sweep.doubt, support=ran.support, iterations=ran.iterations, inliers=ran.inliers,
                             ransac_inliers=sweep.ransac_inliers, sigma=sweep.sigma, scan=clouds.scan,
                             keypoints=clouds.source, timings=sweep.timings)
        if self.frames:
            self.frames[-1].scan = self.frames[-1].keypoints = None
        self.poses.append(pose)
        self.frames.append(record)
        self._skipped += best is None and sweep.phase.start
        return pose
