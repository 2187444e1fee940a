"""Before/after check of the pipelines on two checkouts: the same outputs, and their wall times (one torch thread).

Runs the odometry (``icp`` and the default ``auto`` mode, with per-point timestamps) over a generated sequence with
motion distortion, and ``register()`` (FPFH) on the real KITTI pair; writes poses, transforms and min-of-N times to
a ``.npz``. Generate the sequence once, run the script under each checkout's interpreter alternately, compare::

    python bench/ab_pipeline.py run A.npz            # e.g. under the "before" checkout's venv
    python bench/ab_pipeline.py run B.npz
    python bench/ab_pipeline.py compare A.npz B.npz  # largest pose difference and the time ratios B / A

``record`` runs the odometry once per scenario (every mode and schedule, with and without timestamps, a sensor
dropout, a 10 m jump, a degraded start, a non-default config) on the same generated sequence and writes every pose,
every ``FrameRecord`` field and the final map; ``same`` compares two recordings array by array (no timings; the map
as its set of points, whatever the table's slot order)::

    python bench/ab_pipeline.py record A.npz
    python bench/ab_pipeline.py same A.npz B.npz     # arrays compared, largest difference, names that differ
"""

from __future__ import annotations

import functools
import sys
import time
from pathlib import Path

import numpy as np
import torch

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti00_pair"
SEQUENCE = Path("/tmp/kdd_warp_ab_sequence")
FRAMES, REPEATS = 40, 3


def ensure_sequence() -> None:
    """One torch thread, and the generated sequence (40 sweeps with motion distortion) written once."""
    torch.set_num_threads(1)
    if not SEQUENCE.exists():
        from kdd_warp.datasets import generate_sequence

        generate_sequence(SEQUENCE, n_frames=FRAMES, seed=3, motion_distortion=True, range_noise=0.01)


@functools.cache
def sweeps() -> list:
    """The generated sequence's frames, read once per process."""
    from kdd_warp.datasets import open_sequence

    return list(open_sequence(SEQUENCE))[:FRAMES]


def odometry(mode: str) -> tuple[np.ndarray, float]:
    from kdd_warp import KDDOdometry, OdometryConfig

    frames = sweeps()
    odo = KDDOdometry(OdometryConfig(mode=mode, torch_threads=1))
    start = time.perf_counter()
    for frame in frames:
        stamps = np.linspace(0.0, 1.0, frame.points.shape[0])  # the generator sweeps in point order
        odo.register_frame(frame.points, stamps)
    return np.stack(odo.poses), (time.perf_counter() - start) / len(frames)


def register_pair() -> tuple[np.ndarray, float]:
    from kdd_warp import register
    from kdd_warp.datasets.io import read_bin

    source = read_bin(DATA / "000001_xyz.bin", columns=3)[0]
    target = read_bin(DATA / "000000_xyzi.bin", columns=4)[0]
    start = time.perf_counter()
    result = register(source, target, descriptor="fpfh")
    return result.transformation, time.perf_counter() - start


def run(out: Path) -> None:
    ensure_sequence()
    cases = {"odometry_icp": lambda: odometry("icp"), "odometry_auto": lambda: odometry("auto"),
             "register_fpfh": register_pair}
    results = {}
    for name, case in cases.items():
        case()  # compile and warm up
        outputs, seconds = zip(*(case() for _ in range(REPEATS)), strict=True)
        results[name] = outputs[0]
        results[name + "_seconds"] = min(seconds)
        print(f"{name}: {1e3 * min(seconds):.1f} ms", flush=True)
    np.savez(out, **results)


def compare(a: Path, b: Path) -> None:
    before, after = np.load(a), np.load(b)
    for name in ("odometry_icp", "odometry_auto", "register_fpfh"):
        deviation = np.abs(before[name] - after[name]).max()
        ratio = after[name + "_seconds"] / before[name + "_seconds"]
        print(f"{name}: max |Δ| {deviation:.3g}, time after/before {ratio:.3f}")


RECORD_FRAMES = 16
SCENARIOS = {  # name: (config keys, frames taken from the sequence, timestamps)
    "icp": ({"mode": "icp"}, range(RECORD_FRAMES), True),
    "icp_no_stamps": ({"mode": "icp"}, range(RECORD_FRAMES), False),
    "fpfh": ({"mode": "fpfh"}, range(RECORD_FRAMES), True),
    "fpfh_always": ({"mode": "fpfh", "front_end_schedule": "always"}, range(10), True),
    "tckdd": ({"mode": "tckdd"}, range(RECORD_FRAMES), True),
    "tckdd_always": ({"mode": "tckdd", "front_end_schedule": "always"}, range(8), False),
    "tckdd_gated": ({"mode": "tckdd", "point_max_uncertainty": 2.0}, range(8), True),
    "auto_dropout": ({}, [*range(6), *range(9, RECORD_FRAMES + 3)], True),
    "icp_jump": ({"mode": "icp"}, [*range(5), *range(15, 25)], True),
    "fpfh_jump": ({"mode": "fpfh"}, [*range(5), *range(15, 25)], True),
    "tckdd_jump": ({"mode": "tckdd"}, [*range(5), *range(15, 25)], False),
    "degraded_start": ({"mode": "fpfh"}, ["empty", "tiny", *range(10)], True),
    "bootstrap_1_no_deskew": ({"mode": "fpfh", "bootstrap_frames": 1, "deskew": False, "max_range": 60.0,
                               "min_range": 2.0, "surfel_range": 0.5}, range(10), True),
}


def record_runs() -> dict[str, np.ndarray]:
    """Every scenario's poses, ``FrameRecord`` fields (timings excepted), last scan and keypoints, and final map."""
    from kdd_warp import KDDOdometry, OdometryConfig

    frames = sweeps()
    out = {}
    for name, (keys, take, timestamps) in SCENARIOS.items():
        odo = KDDOdometry(OdometryConfig(torch_threads=1, **keys))
        for i in take:
            points = frames[i].points if isinstance(i, int) else (
                np.zeros((0, 3)) if i == "empty" else frames[0].points[:10])
            odo.register_frame(points, np.linspace(0.0, 1.0, points.shape[0]) if timestamps else None)
        out[f"{name}/poses"] = np.stack(odo.poses)
        for field in ("lost", "unexplained", "degenerate", "guess", "front_end", "doubt", "support", "iterations",
                      "inliers", "ransac_inliers", "sigma", "index"):
            out[f"{name}/{field}"] = np.array([getattr(r, field) for r in odo.frames])
        out[f"{name}/scan"] = odo.frames[-1].scan.cpu().numpy()
        out[f"{name}/keypoints"] = odo.frames[-1].keypoints.cpu().numpy()
        out[f"{name}/map"] = odo.map.points().cpu().numpy()
        print(f"{name}: {len(odo.poses)} frames", flush=True)
    return out


def same(a: Path, b: Path) -> None:
    before, after = np.load(a), np.load(b)
    if set(before.files) != set(after.files):
        raise SystemExit(f"different arrays: {sorted(set(before.files) ^ set(after.files))}")
    worst, differ = 0.0, []
    for name in before.files:
        x, y = before[name], after[name]
        if name.endswith("/map") and x.ndim == 2:  # the map's contents: its points in any slot order
            x, y = (v[np.lexsort(v.T[::-1])] for v in (x, y))
        if x.shape != y.shape or x.dtype != y.dtype:
            differ.append(f"{name} (shape/dtype)")
            continue
        if x.dtype.kind in "fc":
            deviation = float(np.abs(x - y).max()) if x.size else 0.0
            worst = max(worst, deviation)
            if deviation > 0:
                differ.append(f"{name} ({deviation:.3g})")
        elif not np.array_equal(x, y):
            differ.append(name)
    print(f"{len(before.files)} arrays, max |Δ| {worst:.3g}; differing: {differ or 'none'}")


if __name__ == "__main__":
    if sys.argv[1:2] == ["run"]:
        run(Path(sys.argv[2]))
    elif sys.argv[1:2] == ["record"]:
        ensure_sequence()
        np.savez(sys.argv[2], **record_runs())
    elif sys.argv[1:2] == ["same"]:
        same(Path(sys.argv[2]), Path(sys.argv[3]))
    elif sys.argv[1:2] == ["compare"]:
        compare(Path(sys.argv[2]), Path(sys.argv[3]))
    else:
        raise SystemExit(__doc__)
