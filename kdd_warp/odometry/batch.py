"""BatchOdometry: many odometries stepping together on one device, one launch per stage for all of them.

Each drive is a :class:`~.pipeline.KDDOdometry` (its own map, motion model, threshold, front-end policy, bootstrap,
poses and records). :meth:`BatchOdometry.register_frames` takes one sweep per drive (None: no sweep this step) and
runs ``register_frame``'s steps for all of them:

1. check every sweep (shape, dtype, device: a bad one raises before any drive steps) and, in one host read, its
   values: a sweep with NaN or inf is registered as an empty sweep (lost, the prediction stands) and its error kept
   in ``bad_frames``, as the runner does with a frame that cannot be registered;
2. preprocess every sweep in one batched pass (:class:`~kdd_warp.structures.batch_sweep.BatchPreprocessor`);
3. guess, per drive (the front-ends run where the schedule asks: the first motion, or every sweep with
   ``"always"``);
4. register: the drives that register scan-to-map do so together, one Gauss-Newton system launch and one step
   launch per iteration for all and then their support count, captured once and replayed with one host read
   (:class:`~kdd_warp.structures.batch_gauss_newton.BatchGaussNewton`); the bootstrap's scan-to-scan registrations
   (frames 1 to ``bootstrap_frames``) run per drive;
5. settle, per drive (a registration in doubt gets its front-end's second opinion);
6. update the threshold and motion model per drive, and the maps in one batched integration
   (:class:`~kdd_warp.structures.batch_voxel_map.VoxelMaps`);
7. record each drive's pose and :class:`~.pipeline.FrameRecord`.

A drive's poses and records are those of its single run (bitwise on the CPU); its ``timings`` hold the batched
stages' wall times, which its step shares with the other drives. A drive that raises leaves the batch: ``errors``
keeps why, and it takes no more sweeps.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np
import torch

from .._checks import as_points, as_tensor, check_int, check_tensor, check_transform
from ..structures.batch_gauss_newton import BatchGaussNewton
from ..structures.batch_sweep import BatchPreprocessor
from ..structures.batch_voxel_map import BatchScanInputs, VoxelMaps
from .config import OdometryConfig
from .context import Candidate, Sweep
from .pipeline import FrameRecord, KDDOdometry

Checked = tuple[torch.Tensor, torch.Tensor | None]


class BatchOdometry:
    """``n_drives`` odometries of one ``config`` on ``device``, stepped together (see the module docstring).

    ``initial_poses``: one 4×4 rigid ``T_world_lidar`` per drive (default the identity each). ``drives`` holds the
    :class:`~.pipeline.KDDOdometry` of each drive (its ``poses``, ``frames`` and ``map``); ``errors[k]`` is None
    or the error that made drive ``k`` leave the batch; ``bad_frames[k]`` the ``(frame, error)`` of its sweeps
    registered as empty ones. A TCKDD saliency gate (a finite ``point_max_uncertainty`` or
    ``voxel_max_uncertainty`` in mode ``"tckdd"``) is not batched: ``ValueError``.
    """

    def __init__(self, config: OdometryConfig | None = None, n_drives: int = 1, device: str | torch.device = "cpu",
                 initial_poses: Sequence[np.ndarray] | None = None):
        n = check_int("n_drives", n_drives, low=1)
        if initial_poses is None:
            initial_poses = [None] * n
        elif len(initial_poses) != n:
            raise ValueError(f"initial_poses has {len(initial_poses)} poses for {n} drives")
        else:
            initial_poses = [check_transform(f"initial_poses[{k}]", p) for k, p in enumerate(initial_poses)]
        config = OdometryConfig() if config is None else config
        self.drives = [KDDOdometry(config, device, initial_pose=pose) for pose in initial_poses]
        first = self.drives[0]
        self.config, self.device, self.mode = first.config, first.device, first.mode
        gate = min(self.config.map.point_max_uncertainty, self.config.map.voxel_max_uncertainty)
        if self.mode == "tckdd" and gate < math.inf:
            raise ValueError("BatchOdometry does not batch the TCKDD saliency gate: leave point_max_uncertainty and "
                             "voxel_max_uncertainty at inf, or run KDDOdometry per drive")
        self._preprocess = BatchPreprocessor(first.preprocess)
        self._maps = VoxelMaps([d.map for d in self.drives])
        self._gauss_newton = BatchGaussNewton(n, self.device)
        self._scans = BatchScanInputs(n, self.device)  # the registration points and pair rules the ICP runs read
        self.reset()

    def reset(self) -> None:
        """Forget every frame of every drive; every drive takes sweeps again."""
        for drive in self.drives:
            drive.reset()
        self.errors: list[str | None] = [None] * len(self.drives)
        self.bad_frames: list[list[tuple[int, str]]] = [[] for _ in self.drives]

    @property
    def poses(self) -> list[list[np.ndarray]]:
        """Each drive's poses (``KDDOdometry.poses``)."""
        return [d.poses for d in self.drives]

    @property
    def frames(self) -> list[list[FrameRecord]]:
        """Each drive's records (``KDDOdometry.frames``)."""
        return [d.frames for d in self.drives]

    def register_frames(self, points: Sequence, timestamps: Sequence | None = None) -> list[np.ndarray | None]:
        """Register one sweep per drive and return each drive's pose.

        Args:
            points: one entry per drive: ``[N_k, 3]`` float32/float64 sensor-frame points (a torch tensor on the
                batch's device, a numpy array or an Open3D point cloud), or None for a drive without a sweep.
            timestamps: None, or one entry per drive: None or ``[N_k]`` per-point times (as
                ``KDDOdometry.register_frame``'s).

        Returns:
            Per drive the 4×4 float64 ``T_world_lidar`` of its sweep, None for a drive without a sweep or out of
            the batch (``errors``).
        """
        sweeps = self._check(points, timestamps)
        with self.drives[0]._torch_threads():
            return self._step(sweeps)

    # -- checks --------------------------------------------------------------------------------------------
    def _check(self, points: Sequence, timestamps: Sequence | None) -> list[Checked | None]:
        """The sweeps as tensors on the device; shapes, dtypes and devices checked, values not."""
        n = len(self.drives)
        if not isinstance(points, (list, tuple)):
            raise TypeError(f"points must be a list of one sweep per drive (None: no sweep), got "
                            f"{type(points).__name__}")
        if len(points) != n:
            raise ValueError(f"points has {len(points)} sweeps for {n} drives")
        if timestamps is None:
            timestamps = [None] * n
        elif not isinstance(timestamps, (list, tuple)):
            raise TypeError(f"timestamps must be None or a list of one entry per drive, got "
                            f"{type(timestamps).__name__}")
        elif len(timestamps) != n:
            raise ValueError(f"timestamps has {len(timestamps)} entries for {n} drives")
        checked: list[Checked | None] = []
        for k, (cloud, times) in enumerate(zip(points, timestamps, strict=True)):
            if cloud is None:
                if times is not None:
                    raise ValueError(f"timestamps[{k}] is given but points[{k}] is None")
                checked.append(None)
                continue
            p = as_points(f"points[{k}]", cloud, self.device, finite=False)
            s = None
            if times is not None:
                s = check_tensor(f"timestamps[{k}]", as_tensor(f"timestamps[{k}]", times, self.device), ndim=1,
                                 finite=False)
                if s.shape[0] != p.shape[0]:
                    raise ValueError(f"timestamps[{k}] has {s.shape[0]} rows but points[{k}] has {p.shape[0]}")
            checked.append((p, s))
        return checked

    def _finite(self, sweeps: list[Checked]) -> list[bool]:
        """Whether each sweep's points and timestamps are finite: one host read. Their L1 norms come in one fused
        launch (``torch._foreach_norm``) and are finite when every value is; a drive whose norm is not (a NaN or an
        inf, or finite values whose norm overflows) is checked value by value."""
        if not sweeps:
            return []
        tensors = [t for p, s in sweeps for t in (p, s) if t is not None]
        finite = torch.isfinite(torch.stack(torch._foreach_norm(tensors, 1))).tolist()
        flags, row = [], 0
        for p, s in sweeps:
            parts = (p,) if s is None else (p, s)
            ok = all(finite[row:row + len(parts)])
            flags.append(ok or all(bool(torch.isfinite(t).all()) for t in parts))
            row += len(parts)
        return flags

    def _fail(self, k: int, error: Exception) -> None:
        self.errors[k] = f"{type(error).__name__}: {error}" if str(error) else type(error).__name__

    def _live(self, drives: Sequence[int]) -> list[int]:
        return [k for k in drives if self.errors[k] is None]

    # -- the step ------------------------------------------------------------------------------------------
    def _step(self, checked: list[Checked | None]) -> list[np.ndarray | None]:
        start = time.perf_counter()
        active = [k for k, s in enumerate(checked) if s is not None and self.errors[k] is None]
        sweeps: dict[int, Sweep] = {}
        for k, finite in zip(active, self._finite([checked[k] for k in active]), strict=True):
            if not finite:  # the single run's check's words
                name = "points" if not bool(torch.isfinite(checked[k][0]).all()) else "timestamps"
                self.bad_frames[k].append((len(self.drives[k].poses), f"{name} contains NaN or inf"))
                checked[k] = (torch.zeros((0, 3), dtype=torch.float32, device=self.device), None)
            sweeps[k] = self.drives[k]._start(*checked[k])
        self._preprocess_all(active, sweeps)
        best, bootstrapped = self._guess_all(active, sweeps)
        self._register_on_maps(best, [k for k in self._live(best) if k not in bootstrapped], sweeps)
        outcomes, frames = {}, {}
        for k in self._live(active):
            drive, sweep = self.drives[k], sweeps[k]
            try:
                b, pose, lost, unexplained = drive._settle(sweep, best.get(k))
                t0 = time.perf_counter()
                frame = drive._update(sweep, b, pose, keep=not lost and not unexplained)
                sweep.timings["update"] += time.perf_counter() - t0
            except Exception as e:  # noqa: BLE001 - the drive leaves the batch with its error
                self._fail(k, e)
                continue
            outcomes[k] = (b, pose, lost, unexplained)
            if frame is not None:
                frames[k] = frame
        self._integrate_all(frames, outcomes, sweeps)
        results: list[np.ndarray | None] = [None] * len(self.drives)
        elapsed = time.perf_counter() - start
        for k in self._live(outcomes):
            sweeps[k].timings["total"] = elapsed
            results[k] = self.drives[k]._record(sweeps[k], *outcomes[k])
        return results

    def _preprocess_all(self, active: list[int], sweeps: dict[int, Sweep]) -> None:
        """Every sweep's crop, deskew (with its drive's last motion) and subsampling: one batched pass."""
        t0 = time.perf_counter()
        clouds = self._preprocess([sweeps[k].points for k in active], [sweeps[k].stamps for k in active],
                                  [self.drives[k].motion.delta for k in active])
        elapsed = time.perf_counter() - t0
        for k, c in zip(active, clouds, strict=True):
            sweeps[k].clouds = c
            sweeps[k].timings["preprocess"] = elapsed

    def _guess_all(self, active: list[int], sweeps: dict[int, Sweep]) -> tuple[dict[int, Candidate], set[int]]:
        """Each usable sweep's first registration start, and the drives the bootstrap registered here, one by
        one."""
        best: dict[int, Candidate] = {}
        bootstrapped: set[int] = set()
        for k in active:
            drive, sweep = self.drives[k], sweeps[k]
            try:
                candidate = drive._guess(sweep)
                if candidate is not None and sweep.phase.bootstrap and drive.bootstrap.ready:
                    candidate = drive._register(sweep, candidate)
                    bootstrapped.add(k)
            except Exception as e:  # noqa: BLE001
                self._fail(k, e)
                continue
            if candidate is not None:
                best[k] = candidate
        return best, bootstrapped

    def _register_on_maps(self, best: dict[int, Candidate], waiting: list[int], sweeps: dict[int, Sweep]) -> None:
        """Scan-to-map ICP of the ``waiting`` drives on their maps, together; then their support. A drive whose map
        is empty keeps its start (frame 0)."""
        icp = [k for k, (live, _) in zip(waiting, self._maps.stats(waiting), strict=True) if live]
        for k in waiting:
            if k not in icp:
                best[k].pose = best[k].start
        if not icp:
            return
        t0 = time.perf_counter()
        c, v = self.config.icp, self.config.map.voxel_size
        sources = [best[k].clouds.source for k in icp]
        drives = [self.drives[k] for k in icp]
        self._scans.load(sources, [d.threshold.max_distance for d in drives],
                         [d.threshold.kernel_scale for d in drives], v if c.surfel_range is None else c.surfel_range,
                         self.config.validation.guess_support_radius)
        system = self._maps.icp_launcher(icp, self._scans, self._gauss_newton)  # the same buffers step after step:
        starts = [d.map.local_pose(best[k].start) for d, k in zip(drives, icp, strict=True)]
        runs = self._gauss_newton.run(system.launch, icp, starts, c.max_iterations, c.tolerance, key=system.key,
                                      support=system.support)  # the captured runs replayed, their support counted
        for d, k, gn in zip(drives, icp, runs, strict=True):
            best[k].pose = d._icp_pose(best[k], gn)
        elapsed = time.perf_counter() - t0
        for k in icp:
            sweeps[k].timings["icp"] += elapsed

    def _integrate_all(self, frames: dict[int, torch.Tensor], outcomes: dict, sweeps: dict[int, Sweep]) -> None:
        """The kept sweeps into their drives' maps, at their poses: one batched integration."""
        drives = self._live(frames)
        if not drives:
            return
        t0 = time.perf_counter()
        failed = self._maps.integrate(drives, torch.cat([frames[k] for k in drives]),
                                      [frames[k].shape[0] for k in drives], [outcomes[k][1] for k in drives])
        for k, e in failed.items():
            self._fail(k, e)
        elapsed = time.perf_counter() - t0
        for k in drives:
            sweeps[k].timings["update"] += elapsed
