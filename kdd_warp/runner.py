"""One odometry run over a sequence, with every result file a run leaves: the unit the CLI and batches compose.

``run_sequence`` registers the frames of a :class:`~kdd_warp.datasets.frame.Sequence` with
:class:`~kdd_warp.odometry.pipeline.KDDOdometry` and writes into ``out``: ``config.yaml`` (the configuration that ran,
front-end resolved), ``poses_kitti.txt``, ``poses_tum.txt``, ``timings.csv``/``timings.json`` (seconds per frame and
stage, and whether the frame was lost), ``summary.json`` (frames, frames tracked, wall time, frames/s over the frames
that loaded no Warp kernels, the frames that did and whether any compiled, device, map memory, lost and unreadable
frames, what the front-ends did (``KDDOdometry.front_end_summary``), and with ground truth the KITTI/ATE/RPE
metrics; strict JSON: a value that cannot be computed is null with a reason),
``trajectory.png`` (coloured by error with ground truth) and ``map.png`` (top view of the final local map).

Work is never lost: a frame that cannot be read or registered (a corrupt file, NaN points) is registered as an empty
sweep, so it keeps the constant-velocity pose and is flagged lost, and the run goes on; any other error, or Ctrl-C,
stops the run after the result files of the frames done are written (``summary.json`` says ``"complete": false``).
:func:`results_dir` is the output-folder policy (a new timestamped folder per run and a ``latest`` link, as KISS-ICP).
"""

from __future__ import annotations

import csv
import datetime
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .datasets.frame import Sequence
from .datasets.io import write_map_ply
from .odometry.config import OdometryConfig
from .summary import RunSummary, check_map_path, write_json

FRAME_ERRORS = (ValueError, TypeError, OSError, EOFError)  # a bad frame: flagged lost, the run goes on


class RunStopped(RuntimeError):
    """A run that stopped before its last frame; the results of the frames done are in ``out``."""

    def __init__(self, message: str, out: Path, summary: RunSummary):
        super().__init__(message)
        self.out, self.summary = out, summary


def results_dir(root: Path | str, now: datetime.datetime | None = None) -> Path:
    """A new, empty folder for one run's results: ``root/YYYY-MM-DD_HH-MM-SS`` (``_2``, ``_3``, ... when taken), with
    ``root/latest`` a symlink to it, as KISS-ICP's pipeline does, so that no run overwrites another's results."""
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise ValueError(f"{root} is a file; the results folder (--out) must be a folder")
    stamp = (now or datetime.datetime.now()).strftime("%Y-%m-%d_%H-%M-%S")
    root.mkdir(parents=True, exist_ok=True)
    for k in range(1, 1000):
        run = root / (stamp if k == 1 else f"{stamp}_{k}")
        try:
            run.mkdir()
            break
        except FileExistsError:
            continue
    else:
        raise ValueError(f"{root}: 999 result folders named {stamp}_*: clean it up")
    latest = root / "latest"
    if latest.is_symlink():
        latest.unlink()
    if not latest.exists():
        try:
            latest.symlink_to(run.name, target_is_directory=True)
        except OSError:
            pass  # a file system without symlinks: the timestamped folder is the result
    return run


def run_sequence(sequence: Sequence, out: Path, config: OdometryConfig | None = None, device: str = "cpu",
                 max_frames: int | None = None, on_frame: Callable[[int, int], None] | None = None,
                 save_map: Path | None = None) -> RunSummary:
    """Run odometry over ``sequence`` (at most ``max_frames``), write the results into ``out``; returns the summary.

    ``on_frame(i, n)`` is called after frame ``i`` of ``n`` (a progress bar's hook). ``save_map`` exports the final
    local map as PLY (checked by :func:`check_map_path` before the run). Frame 0 is read before anything else, so a
    sequence that cannot be read fails at once; later unreadable frames are flagged lost (see the module docstring).
    Raises :class:`RunStopped` (results of the frames done written) when the run cannot go on.
    """
    from ._warp import kernel_cache_stamp, kernel_loads
    from .odometry.pipeline import KDDOdometry

    n = len(sequence) if max_frames is None else min(max_frames, len(sequence))
    if n == 0:
        raise ValueError("the sequence has no scans")
    if save_map is not None:
        save_map = check_map_path(save_map)
    first = sequence[0]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    odometry = KDDOdometry(config, device=device)
    odometry.config.replace(mode=odometry.mode).save_yaml(out / "config.yaml")
    poses, timings, bad = [], [], []
    warmup = {"frames": [], "compiled": False}
    start = time.perf_counter()
    first_s = 0.0
    try:
        for i in range(n):
            loads, stamp = kernel_loads(), kernel_cache_stamp()
            t0 = time.perf_counter()
            try:
                frame = first if i == 0 else sequence[i]
                pose = odometry.register_frame(frame.points, frame.timestamps)
                points = int(frame.points.shape[0])
            except FRAME_ERRORS as e:
                bad.append({"frame": i, "file": str(sequence.files[i]), "error": str(e)})
                pose, points = odometry.register_frame(np.zeros((0, 3), dtype=np.float32)), 0
            poses.append(np.asarray(pose, dtype=np.float64))
            record = odometry.frames[-1]
            timings.append({"frame": i, "points": points, "lost": int(bool(getattr(record, "lost", False))),
                            "total_s": time.perf_counter() - t0,
                            **{f"{k}_s": float(v) for k, v in record.timings.items()}})
            if kernel_loads() != loads:
                warmup["frames"].append(i)
            warmup["compiled"] = warmup["compiled"] or kernel_cache_stamp() != stamp
            if i == 0:
                first_s = time.perf_counter() - start
            if on_frame is not None:
                on_frame(i, n)
    except BaseException as e:
        summary = _write_results(sequence, out, odometry, poses, timings, bad, time.perf_counter() - start, first_s,
                                 device, warmup, stopped=f"{type(e).__name__}: {e}" if str(e) else type(e).__name__)
        if isinstance(e, Exception):
            raise RunStopped(f"stopped at frame {len(poses)} of {n}: {e}", out, summary) from e
        raise
    summary = _write_results(sequence, out, odometry, poses, timings, bad, time.perf_counter() - start, first_s,
                             device, warmup)
    if save_map is not None:
        surfels = odometry.map.surfels()
        write_map_ply(save_map, *(t.cpu().numpy() for t in (odometry.map.points(), *surfels)))
    return summary


def _write_results(sequence: Sequence, out: Path, odometry, poses: list[np.ndarray], timings: list[dict],
                   bad: list[dict], wall: float, first_s: float, device: str, warmup: dict,
                   stopped: str | None = None) -> RunSummary:
    """Every result file of the frames done; returns the summary. ``warmup``: the frames that loaded Warp kernels
    and whether any compiled."""
    from .datasets.io import write_kitti_poses, write_tum_poses
    from .evaluation.metrics import trajectory_metrics
    from .evaluation.plots import plot_map, plot_trajectories

    n = len(poses)
    poses = np.stack(poses) if poses else np.zeros((0, 4, 4))
    times = sequence.times[:n] if sequence.times is not None else np.arange(n) * 0.1
    write_kitti_poses(out / "poses_kitti.txt", poses)
    write_tum_poses(out / "poses_tum.txt", times, poses)
    _write_timings(out, timings)
    loading = set(warmup["frames"])
    steady = [row["total_s"] for row in timings if row["frame"] not in loading]
    steady_s = sum(steady)
    lost = [i for i, f in enumerate(odometry.frames[:n]) if getattr(f, "lost", False)]
    summary = RunSummary(
        complete=stopped is None, frames=n, tracked_frames=n - len(lost), wall_s=wall, first_frame_s=first_s,
        fps=len(steady) / steady_s if steady_s > 0 else None, warmup_frames=sorted(loading),
        warmup_s=sum(row["total_s"] for row in timings if row["frame"] in loading),
        compiled_kernels=warmup["compiled"], device=str(device), map_memory_bytes=int(odometry.map.memory_bytes()),
        lost_frames=lost, bad_frames=bad,
        front_end=odometry.front_end_summary() if hasattr(odometry, "front_end_summary") else None, stopped=stopped)
    gt = sequence.poses[:n] if sequence.poses is not None else None
    if gt is not None and n >= 2:
        summary.has_ground_truth = True
        try:
            summary.metrics = trajectory_metrics(gt, poses)
        except ValueError as e:
            summary.metrics_reason = str(e)
    write_json(out / "summary.json", summary.to_dict())
    if n:
        plot_trajectories(out / "trajectory.png", poses, gt if summary.metrics else None, title=f"{n} frames")
        plot_map(out / "map.png", odometry.map.points().cpu().numpy(), poses, title="local map")
    return summary


def _write_timings(out: Path, timings: list[dict]) -> None:
    """Per-frame timings as CSV (one column per stage) and JSON."""
    columns = list(dict.fromkeys(k for row in timings for k in row)) or ["frame"]
    with open(out / "timings.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows(timings)
    write_json(out / "timings.json", timings)
