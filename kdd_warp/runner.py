"""One odometry run over a sequence, with every result file a run leaves: the unit the CLI and batches compose.

``run_sequence`` registers the frames of a :class:`~kdd_warp.datasets.frame.Sequence` with
:class:`~kdd_warp.odometry.pipeline.KDDOdometry` and writes into ``out``: ``poses_kitti.txt``, ``poses_tum.txt``,
``timings.csv``/``timings.json`` (seconds per frame and stage), ``summary.json`` (frames, wall time, frames/s, lost
frames, device, map memory and, with ground truth, the KITTI/ATE/RPE metrics) and ``trajectory.png``.
"""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .datasets.frame import Sequence
from .odometry.config import OdometryConfig


def run_sequence(sequence: Sequence, out: Path, config: OdometryConfig | None = None, device: str = "cpu",
                 max_frames: int | None = None, on_frame: Callable[[int, int], None] | None = None,
                 save_map: Path | None = None) -> dict:
    """Run odometry over ``sequence`` (at most ``max_frames``), write the results into ``out``; returns the summary.

    ``on_frame(i, n)`` is called after frame ``i`` of ``n`` (a progress bar's hook). ``save_map`` exports the final
    local map (``.ply``/``.pcd``/``.npy``).
    """
    from .datasets.io import write_kitti_poses, write_tum_poses
    from .evaluation.metrics import trajectory_metrics
    from .evaluation.plots import plot_trajectories
    from .odometry.pipeline import KDDOdometry

    n = len(sequence) if max_frames is None else min(max_frames, len(sequence))
    if n == 0:
        raise ValueError("the sequence has no scans")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    odometry = KDDOdometry(config, device=device)
    poses, timings = [], []
    start = time.perf_counter()
    for i in range(n):
        frame = sequence[i]
        t0 = time.perf_counter()
        poses.append(np.asarray(odometry.register_frame(frame.points, frame.timestamps), dtype=np.float64))
        timings.append({"frame": i, "points": int(frame.points.shape[0]), "total_s": time.perf_counter() - t0,
                        **{f"{k}_s": float(v) for k, v in odometry.frames[-1].timings.items()}})
        if on_frame is not None:
            on_frame(i, n)
    wall = time.perf_counter() - start
    poses = np.stack(poses)

    times = sequence.times[:n] if sequence.times is not None else np.arange(n) * 0.1
    write_kitti_poses(out / "poses_kitti.txt", poses)
    write_tum_poses(out / "poses_tum.txt", times, poses)
    _write_timings(out, timings)
    summary = {"frames": n, "wall_s": wall, "fps": n / wall, "device": str(device),
               "map_memory_bytes": int(odometry.map.memory_bytes())}
    summary["lost_frames"] = sum(record.lost for record in odometry.frames)
    gt = sequence.poses[:n] if sequence.poses is not None else None
    if gt is not None and n >= 2:
        summary["metrics"] = trajectory_metrics(gt, poses)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    plot_trajectories(out / "trajectory.png", poses, gt, title=f"{n} frames")
    if save_map is not None:
        odometry.map.export(save_map)
    return summary


def _write_timings(out: Path, timings: list[dict]) -> None:
    """Per-frame timings as CSV (one column per stage) and JSON."""
    columns = list(dict.fromkeys(k for row in timings for k in row))
    with open(out / "timings.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows(timings)
    (out / "timings.json").write_text(json.dumps(timings, indent=1))
