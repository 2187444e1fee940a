"""Where an odometry sweep's time goes on CUDA: wall time per sweep against the GPU's busy time, kernels and syncs.

    python bench/gpu/profile_sweep.py [--mode icp] [--schedule doubt] [--frames 60] [--azimuth 2000] [--profiled 20]
                                      [--drives K] [--kiss] [--block-dim N] [--host N]

Runs ``KDDOdometry`` over a generated 64-beam sequence (10 m/s, 10 Hz) on CUDA. Steady state is every sweep from
frame 10 on (no compile, no bootstrap): prints the median and mean wall time per sweep and its stages, then
profiles ``--profiled`` steady sweeps with ``torch.profiler`` (CUPTI sees Warp's kernels too) and prints per sweep
the kernels launched, their summed GPU time, the host-device synchronisations and copies, and the kernels and
runtime calls that take most. ``--drives K``: a ``BatchOdometry`` of K drives on the same sweeps, figures per step.
``--host N``: then N steady sweeps under cProfile, the host's functions by own time. ``--kiss``: first KISS-ICP
(its Python API, default config, every core) over the same sweeps, steady median and mean alike: the anchor.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from profiling import print_tables, profiled


def sequence(frames: int, azimuth: int, device: str = "cuda") -> list[torch.Tensor]:
    """``frames`` generated 64-beam sweeps of ``azimuth`` columns (10 m/s, 10 Hz) on ``device``."""
    from kdd_warp.datasets import SyntheticScene, simulate_scan

    scene = SyntheticScene(seed=2, n_frames=frames, speed=10.0, rate_hz=10.0)
    world = scene.trajectory.poses(scene.frame_time(np.arange(frames)))
    return [torch.from_numpy(simulate_scan(scene, world[i], None, azimuth, 0.01, seed=i).points).to(device)
            for i in range(frames)]


def kiss_icp_wall(sweeps: list[torch.Tensor]) -> list[float]:
    """KISS-ICP's seconds per sweep (default config, no deskew, every core) over ``sweeps``."""
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP

    kiss, wall = KissICP(load_config(None)), []
    for points in (s.double().cpu().numpy() for s in sweeps):
        start = time.perf_counter()
        kiss.register_frame(points, np.zeros(0))
        wall.append(time.perf_counter() - start)
    return wall


def steady_line(wall: list[float]) -> str:
    """Median and mean of the steady sweeps (frame 10 on)."""
    steady = wall[10:]
    return (f"median {1e3 * statistics.median(steady):.2f} ms ({1 / statistics.median(steady):.0f} frames/s), "
            f"mean {1e3 * statistics.mean(steady):.2f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mode", default="icp")
    parser.add_argument("--schedule", default="doubt", help="front_end_schedule: doubt or always")
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--azimuth", type=int, default=2000)
    parser.add_argument("--profiled", type=int, default=20)
    parser.add_argument("--drives", type=int, default=0, help="K > 0: a BatchOdometry of K drives, per step")
    parser.add_argument("--kiss", action="store_true", help="KISS-ICP over the same sweeps first")
    parser.add_argument("--block-dim", type=int, default=0, help="threads per block of the system launches")
    parser.add_argument("--host", type=int, default=0, help="N > 0: the host's Python, N steady sweeps under cProfile")
    args = parser.parse_args()
    if args.block_dim:
        from kdd_warp.structures import gauss_newton

        gauss_newton.SYSTEM_BLOCK_DIM = args.block_dim
    from kdd_warp import BatchOdometry, KDDOdometry, OdometryConfig

    sweeps = sequence(args.frames, args.azimuth)
    if args.kiss:
        print(f"KISS-ICP, {sweeps[10].shape[0]} points a sweep, frames 10-{args.frames - 1}: "
              f"{steady_line(kiss_icp_wall(sweeps))}")
    config = OdometryConfig(mode=args.mode, front_end_schedule=args.schedule)
    if args.drives:
        odometry = BatchOdometry(config, args.drives, device="cuda")
        frames = odometry.drives[0].frames
        register = lambda sweep: odometry.register_frames([sweep] * args.drives)  # noqa: E731
    else:
        odometry = KDDOdometry(config, device="cuda")
        frames, register = odometry.frames, odometry.register_frame
    wall = []
    for sweep in sweeps:
        torch.cuda.synchronize()
        start = time.perf_counter()
        register(sweep)
        torch.cuda.synchronize()
        wall.append(time.perf_counter() - start)
    stages = {k: 1e3 * statistics.median(f.timings[k] for f in frames[10:])
              for k in ("preprocess", "front_end", "icp", "update")}
    drives = f", {args.drives} drives a step" if args.drives else ""
    blocks = f", system blocks of {args.block_dim}" if args.block_dim else ""
    print(f"mode {args.mode} ({args.schedule}){drives}{blocks}, {sweeps[10].shape[0]} points a sweep, "
          f"frames 10-{args.frames - 1}: {steady_line(wall)}; median stage ms "
          + ", ".join(f"{k} {v:.2f}" for k, v in stages.items())
          + f"; {statistics.mean(f.iterations for f in frames[10:]):.1f} GN iterations")

    odometry.reset()
    for sweep in sweeps[:10]:
        register(sweep)
    profiled_sweeps = sweeps[10:10 + args.profiled]
    prof, seconds = profiled(lambda: [register(sweep) for sweep in profiled_sweeps])
    n = len(profiled_sweeps)
    print(f"profiled {n} sweeps: wall {1e3 * seconds / n:.2f} ms a sweep (under the profiler)")
    print_tables(prof, n, "sweep")
    if args.host:
        host_profile(lambda: [register(sweep) for sweep in sweeps[10:10 + args.host]], args.host)


def host_profile(work, n: int, rows: int = 30) -> None:
    """The functions that take the host's time in ``work()`` (``n`` sweeps) under cProfile, by own time."""
    import cProfile
    import pstats

    profiler = cProfile.Profile()
    profiler.runcall(work)
    stats = pstats.Stats(profiler)
    print(f"host, {n} sweeps under cProfile: {1e3 * stats.total_tt / n:.2f} ms a sweep; by own time, per sweep:")
    top = sorted(stats.stats.items(), key=lambda kv: -kv[1][2])[:rows]
    for (file, line, name), (_, calls, own, cumulative, _) in top:
        print(f"  {1e3 * own / n:7.3f} ms own {1e3 * cumulative / n:7.3f} ms with callees {calls / n:6.1f}x  "
              f"{name} ({Path(file).name}:{line})")


if __name__ == "__main__":
    main()
