"""KDDOdometry against KISS-ICP 1.x on generated drives with sharp turns (20–30° between sweeps at 10 Hz, starting
and stopping at a sweep boundary: the constant-velocity prediction is a whole sweep's turn off there; distorted
sweeps, deskewed with their timestamps): ATE and RPE (kdd_warp.evaluation.metrics), the front-end's runs and
seconds per sweep, for the default (``mode="auto"``: TCKDD when in doubt), the front-end on every sweep
(``front_end_schedule="always"``), ``mode="icp"``, KISS-ICP, and the default without the rotation doubt
(``doubt_rotation=inf``, the doubt rule before).

Run: ``python bench/fast_turns.py [--seeds 0 1 2] [--frames 40] [--azimuth 700] [--device cpu]
[--variants default default_no_rotation_doubt always icp kiss_icp] [--undistorted] [--json out.json]``
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from kdd_warp.evaluation.metrics import absolute_trajectory_error, relative_pose_error
from kdd_warp.odometry.config import OdometryConfig

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from fast_turns import drive, run_kdd, run_kiss  # noqa: E402  (the test's drives, one definition)

VARIANTS = {"default": {}, "default_no_rotation_doubt": {"doubt_rotation": float("inf")},
            "always": {"front_end_schedule": "always"}, "icp": {"mode": "icp"}, "kiss_icp": None}


def evaluate(name: str, frames, gt: np.ndarray, device: str, settings: dict | None, deskew: bool) -> dict:
    """One variant on one drive (timestamps given where ``deskew``): ATE/RPE, the mode's front-end runs (FPFH's
    first motion left out) and the sweeps in doubt (kdd_warp), seconds per sweep."""
    start = time.perf_counter()
    if settings is None:
        poses, runs, doubts = run_kiss(frames, deskew), 0, 0
    else:
        odo = run_kdd(frames, OdometryConfig(**settings), device, deskew)
        poses, summary = np.stack(odo.poses), odo.front_end_summary()
        runs, doubts = summary.runs.get(summary.mode, 0), summary.doubts
    seconds = (time.perf_counter() - start) / len(frames)
    ate, rpe = absolute_trajectory_error(gt, poses), relative_pose_error(gt, poses)
    return {"variant": name, "ate_m": ate["rmse"], "rpe_m": rpe["translation_rmse"],
            "rpe_deg": rpe["rotation_rmse_deg"], "front_end_runs": runs, "doubts": doubts, "s_per_sweep": seconds}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--azimuth", type=int, default=700)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--undistorted", action="store_true", help="every column cast from the sweep's end pose, "
                        "no timestamps given (default: distorted sweeps, deskewed with their timestamps)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = []
    for seed in args.seeds:
        frames, gt = drive(seed, args.frames, args.azimuth, args.device, distorted=not args.undistorted)
        for name in args.variants:
            row = {"seed": seed, **evaluate(name, frames, gt, args.device, VARIANTS[name], not args.undistorted)}
            rows.append(row)
            print(f"seed {seed} {name}: ATE {row['ate_m']:.3f} m, RPE {row['rpe_m']:.3f} m / {row['rpe_deg']:.3f}°, "
                  f"front-end {row['front_end_runs']}/{args.frames}, doubts {row['doubts']}, "
                  f"{row['s_per_sweep']:.2f} s/sweep", flush=True)
    print(f"\n| variant | ATE (m) | RPE (m) | RPE (°) | front-end runs | s/sweep |  ({len(args.seeds)} drives × "
          f"{args.frames} sweeps, {args.azimuth} columns, {'undistorted' if args.undistorted else 'distorted'}, "
          f"{args.device})\n|---|---|---|---|---|---|")
    for name in args.variants:
        mine = [r for r in rows if r["variant"] == name]
        mean = {k: float(np.mean([r[k] for r in mine])) for k in ("ate_m", "rpe_m", "rpe_deg", "s_per_sweep")}
        runs = sum(r["front_end_runs"] for r in mine)
        print(f"| {name} | {mean['ate_m']:.3f} | {mean['rpe_m']:.4f} | {mean['rpe_deg']:.3f} | "
              f"{runs}/{len(mine) * args.frames} | {mean['s_per_sweep']:.2f} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
