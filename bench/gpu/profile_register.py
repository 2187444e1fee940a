"""``register()`` per pair, stage by stage, and its recall: the real pairs of ``../shared/data`` (or their pack in
``.device``) and generated KITTI-like pairs 3-15 m apart.

    python bench/gpu/profile_register.py [--device cuda] [--descriptors tckdd,fpfh] [--generated 6] [--profile]

Each descriptor is warmed up on the first pair, then every pair is registered once, synchronised: prints per pair
the milliseconds and whether it is recalled (within 10 cm and 1° of the reference), then per descriptor the median
total and stage times and the recall. ``--profile`` (CUDA) then registers the first pair once more with
synchronised timers around the stages' parts, and once under ``torch.profiler``: the kernels and runtime calls.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

TESTS = Path(__file__).resolve().parents[2] / "tests"
REAL = ("kitti00_pair", "small_gicp_pair")  # the LiDAR pairs (the others are RGB-D or object scale)


def real_pairs() -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    sys.path.insert(0, str(TESTS))
    import pytest
    import real_pairs

    pairs = []
    for name in REAL:
        try:
            pairs.append((name, *real_pairs.load(name)))
        except pytest.skip.Exception as skipped:
            print(f"{name}: skipped ({skipped})")
    return pairs


def generated_pairs(n: int) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """``n`` 64-beam pairs of generated scenes, the source 3-15 m ahead of the target."""
    from kdd_warp.datasets import SyntheticScene, simulate_scan

    pairs = []
    for i in range(n):
        distance = 3.0 + 12.0 * i / max(1, n - 1)
        frames = int(distance / 1.0) + 1  # 10 m/s at 10 Hz: 1 m a frame
        scene = SyntheticScene(seed=100 + i, n_frames=frames + 1, speed=10.0, rate_hz=10.0)
        world = scene.trajectory.poses(scene.frame_time(np.arange(frames + 1)))
        target = simulate_scan(scene, world[0], None, 2000, 0.01, seed=2 * i).points
        source = simulate_scan(scene, world[frames], None, 2000, 0.01, seed=2 * i + 1).points
        pairs.append((f"generated {distance:.0f} m", source, target, np.linalg.inv(world[0]) @ world[frames]))
    return pairs


def recalled(estimate: np.ndarray, reference: np.ndarray) -> bool:
    error = np.linalg.inv(reference) @ estimate
    angle = np.degrees(np.arccos(np.clip((np.trace(error[:3, :3]) - 1) / 2, -1, 1)))
    return bool(np.linalg.norm(error[:3, 3]) < 0.1 and angle < 1.0)


def profile(source: torch.Tensor, target: torch.Tensor, descriptor: str) -> None:
    """One ``register()`` of the pair with synchronised timers around its parts, then one under the profiler."""
    from profiling import SyncedTimers, print_tables, profiled

    import kdd_warp
    from kdd_warp import registration
    from kdd_warp.ops import icp
    from kdd_warp.structures.gauss_newton import DeviceGaussNewton

    timers = SyncedTimers()
    for owner, name in ((registration, "_describe_tckdd"), (registration, "_describe_fpfh"),
                        (registration, "match_descriptors"), (registration, "ransac_register"),
                        (registration, "first_rows"), (registration, "normals_within"), (icp, "nearest_system"),
                        (DeviceGaussNewton, "run"), (icp, "_nearest")):
        timers.patch(owner, name)
    try:
        kdd_warp.register(source, target, descriptor=descriptor)
    finally:
        timers.restore()
    print(f"  {descriptor} parts (synchronised): {timers.summary()}")
    prof, seconds = profiled(lambda: kdd_warp.register(source, target, descriptor=descriptor))
    print(f"  {descriptor} under the profiler: {1e3 * seconds:.1f} ms")
    print_tables(prof, 1, "pair", kernels=25, calls=10)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--descriptors", default="tckdd,fpfh")
    parser.add_argument("--generated", type=int, default=6)
    parser.add_argument("--profile", action="store_true", help="CUDA: the first pair's parts and kernels")
    args = parser.parse_args()
    import kdd_warp

    sync = torch.cuda.synchronize if args.device.startswith("cuda") else (lambda: None)
    pairs = [(name, *(torch.from_numpy(np.ascontiguousarray(c)).to(args.device) for c in (s, t)), ref)
             for name, s, t, ref in real_pairs() + generated_pairs(args.generated)]
    for descriptor in args.descriptors.split(","):
        kdd_warp.register(pairs[0][1], pairs[0][2], descriptor=descriptor)  # warm-up: compile, load the weights
        totals, stages, hits = [], {}, 0
        for name, source, target, reference in pairs:
            sync()
            start = time.perf_counter()
            result = kdd_warp.register(source, target, descriptor=descriptor)
            sync()
            totals.append(1e3 * (time.perf_counter() - start))
            ok = recalled(result.transformation, reference)
            hits += ok
            for k, v in result.timings.items():
                stages.setdefault(k, []).append(1e3 * v)
            print(f"  {descriptor} {name:18s} {totals[-1]:8.1f} ms  {'recalled' if ok else 'MISSED'}  "
                  + ", ".join(f"{k} {1e3 * v:.1f}" for k, v in result.timings.items() if k != "total"))
        print(f"{args.device} register {descriptor}: median {statistics.median(totals):.1f} ms a pair over "
              f"{len(pairs)} pairs, recall {hits}/{len(pairs)}; median stage ms "
              + ", ".join(f"{k} {statistics.median(v):.1f}" for k, v in stages.items() if k != "total"))
        if args.profile:
            profile(pairs[0][1], pairs[0][2], descriptor)


if __name__ == "__main__":
    main()
