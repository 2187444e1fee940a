"""Several sequences through one :class:`~kdd_warp.odometry.batch.BatchOdometry`: one device, the drives stepping
together, each sequence writing what :func:`~kdd_warp.runner.run_sequence` writes.

Drive ``k`` registers frame ``i`` of sequence ``k`` at step ``i``, until its sequence ends. As in a single run, a
frame that cannot be read (or holds NaN) is registered as an empty sweep, flagged lost, and the run goes on; a drive
that raises stops its sequence (its results written, ``"complete": false``) and the others go on; an error of the
whole batch stops every sequence after their results are written (Ctrl-C too, and it is raised again). A frame's
``total_s`` in ``timings`` is its step's wall time, shared by the drives of that step: ``summary.json``'s ``fps``
is the drive's rate, and :class:`DrivesRun`'s ``fps`` the batch's aggregate frames/s over the steps that loaded no
Warp kernels. The next step's frames are read in threads while a step runs.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .datasets.frame import Sequence as FrameSequence
from .odometry.config import OdometryConfig
from .runner import FRAME_ERRORS, _write_results
from .summary import RunSummary


@dataclass
class DrivesRun:
    """What :func:`run_sequences` did: per sequence its :class:`RunSummary` (``complete`` False when it stopped),
    the batch's aggregate steady ``fps`` (None when every step loaded kernels) and its ``wall_s``."""

    summaries: list[RunSummary]
    fps: float | None
    wall_s: float


class _Drive:
    """One sequence's run: its frames to register and what the runner records of them."""

    def __init__(self, sequence: FrameSequence, out: Path, frames: int):
        self.sequence, self.out, self.frames = sequence, out, frames
        self.poses: list[np.ndarray] = []
        self.timings: list[dict] = []
        self.bad: list[dict] = []
        self.warmup = {"frames": [], "compiled": False}
        self.first_s = 0.0
        self.stopped: str | None = None

    def read(self, i: int) -> tuple[np.ndarray, np.ndarray | None, dict | None]:
        """Frame ``i``'s points and timestamps, and None; an unreadable frame is an empty sweep and its bad-frame
        entry."""
        try:
            frame = self.sequence[i]
            return frame.points, frame.timestamps, None
        except FRAME_ERRORS as e:
            return (np.zeros((0, 3), dtype=np.float32), None,
                    {"frame": i, "file": str(self.sequence.files[i]), "error": str(e)})


def run_sequences(sequences: Sequence[FrameSequence], outs: Sequence[Path], config: OdometryConfig | None = None,
                  device: str = "cpu", max_frames: int | None = None,
                  on_frame: Callable[[int, int, int], None] | None = None,
                  save_map: str | None = None) -> DrivesRun:
    """Run ``sequences[k]`` (at most ``max_frames`` each) into ``outs[k]``, all through one ``BatchOdometry`` on
    ``device``; returns the :class:`DrivesRun`. ``on_frame(k, i, n)`` is called after frame ``i`` of ``n`` of
    sequence ``k``; ``save_map``: a file name each final map is written to in its folder. An empty sequence raises
    ``ValueError`` before any runs."""
    from ._warp import kernel_cache_stamp, kernel_loads
    from .datasets.io import write_map_ply
    from .odometry.batch import BatchOdometry

    drives = []
    for sequence, out in zip(sequences, outs, strict=True):
        n = len(sequence) if max_frames is None else min(max_frames, len(sequence))
        if n == 0:
            raise ValueError(f"the sequence of {out} has no scans")
        drives.append(_Drive(sequence, Path(out), n))
    batch = BatchOdometry(config, len(drives), device=device)
    for d in drives:
        d.out.mkdir(parents=True, exist_ok=True)
        batch.config.replace(mode=batch.mode).save_yaml(d.out / "config.yaml")
    start = time.perf_counter()
    steady = {"frames": 0, "seconds": 0.0}
    steps = max(d.frames for d in drives)
    reader = ThreadPoolExecutor(max_workers=min(8, len(drives)))  # the next step's frames load during this one

    def read(i: int) -> dict:
        return {k: reader.submit(d.read, i) for k, d in enumerate(drives) if i < d.frames and d.stopped is None}

    try:
        upcoming = read(0)
        for i in range(steps):
            sweeps = {}
            for k, frame in upcoming.items():
                try:
                    points, stamps, bad = frame.result()
                except Exception as e:  # noqa: BLE001 - the reader failed: this sequence stops, the others go on
                    drives[k].stopped = f"{type(e).__name__}: {e}"
                    continue
                if bad is not None:
                    drives[k].bad.append(bad)
                sweeps[k] = (points, stamps, int(points.shape[0]))
            live = [k for k in sweeps if batch.errors[k] is None]
            upcoming = read(i + 1) if i + 1 < steps else {}
            loads, stamp = kernel_loads(), kernel_cache_stamp()
            t0 = time.perf_counter()
            poses = batch.register_frames([sweeps[k][0] if k in sweeps else None for k in range(len(drives))],
                                          [sweeps[k][1] if k in sweeps else None for k in range(len(drives))])
            seconds = time.perf_counter() - t0
            loaded, compiled = kernel_loads() != loads, kernel_cache_stamp() != stamp
            for k in live:
                d = drives[k]
                if poses[k] is None:  # the drive left the batch
                    d.stopped = batch.errors[k]
                    continue
                flagged = batch.bad_frames[k] and batch.bad_frames[k][-1][0] == len(d.poses)
                if flagged:  # NaN or inf: registered as an empty sweep
                    d.bad.append({"frame": i, "file": str(d.sequence.files[i]), "error": batch.bad_frames[k][-1][1]})
                    sweeps[k] = (None, None, 0)
                d.poses.append(poses[k])
                record = batch.drives[k].frames[-1]
                d.timings.append({"frame": i, "points": sweeps[k][2], "lost": int(record.lost), "total_s": seconds,
                                  **{f"{name}_s": float(v) for name, v in record.timings.items()}})
                if loaded:
                    d.warmup["frames"].append(i)
                d.warmup["compiled"] = d.warmup["compiled"] or compiled
                if i == 0:
                    d.first_s = time.perf_counter() - start
                if on_frame is not None:
                    on_frame(k, i, d.frames)
            if not loaded:
                steady["frames"] += sum(poses[k] is not None for k in live)
                steady["seconds"] += seconds
    except BaseException as e:  # every sequence stops; Ctrl-C goes on up
        reader.shutdown(cancel_futures=True)
        reason = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
        for d in drives:
            d.stopped = d.stopped or (reason if len(d.poses) < d.frames else None)
        summaries = _write_all(batch, drives, time.perf_counter() - start, device)
        if not isinstance(e, Exception):
            raise
        return DrivesRun(summaries, None, time.perf_counter() - start)
    reader.shutdown()
    summaries = _write_all(batch, drives, time.perf_counter() - start, device)
    if save_map is not None:
        for odometry, d in zip(batch.drives, drives, strict=True):
            surfels = odometry.map.surfels()
            write_map_ply(d.out / save_map, *(t.cpu().numpy() for t in (odometry.map.points(), *surfels)))
    fps = steady["frames"] / steady["seconds"] if steady["seconds"] > 0 else None
    return DrivesRun(summaries, fps, time.perf_counter() - start)


def _write_all(batch, drives: list[_Drive], wall: float, device: str) -> list[RunSummary]:
    """Every sequence's result files (``_write_results`` of a single run)."""
    return [_write_results(d.sequence, d.out, odometry, d.poses, d.timings, d.bad, wall, d.first_s, device, d.warmup,
                           stopped=d.stopped)
            for odometry, d in zip(batch.drives, drives, strict=True)]
