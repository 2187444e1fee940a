"""``kdd-warp``: run odometry on a sequence, evaluate trajectories, train, or demo the neighbour search.

The CLI only composes library calls; heavy modules are imported inside the commands so that
``kdd-warp --help`` is instant and commands work as soon as their modules exist.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="kdd-warp", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    odo = sub.add_parser("odometry", help="run KDD odometry on sequences (or a generated synthetic one)")
    odo.add_argument("path", nargs="*", type=Path, help="KITTI sequences or folders of scans (several: a batch)")
    odo.add_argument("--synthetic", action="store_true", help="generate a synthetic sequence and run on it")
    odo.add_argument("--sequence", nargs="+", help="KITTI sequence ids when PATH is a dataset root with sequences/")
    odo.add_argument("--workers", type=int, help="batch on a local Ray with N CPUs (needs kdd-warp[ray])")
    odo.add_argument("--ray", metavar="ADDRESS", help="batch on the Ray cluster at ADDRESS (e.g. auto, host:6379)")
    odo.add_argument("--columns", type=int, default=4, help="float32 values per point in .bin scans (default 4)")
    odo.add_argument("--frames", type=int, help="process at most N frames (synthetic: generate N, default 30)")
    odo.add_argument("--seed", type=int, default=0, help="synthetic scene seed")
    odo.add_argument("--no-distortion", action="store_true", help="synthetic: no motion distortion")
    odo.add_argument("--range-noise", type=float, default=0.02, help="synthetic: range noise sigma (m)")
    odo.add_argument("--device", default="cpu", help="cpu or cuda")
    odo.add_argument("--config", type=Path, help="OdometryConfig YAML")
    odo.add_argument("--out", type=Path, default=Path("out"), help="output folder (default ./out)")
    odo.add_argument("--save-map", type=Path, help="export the final local map (e.g. map.ply)")
    odo.add_argument("--no-progress", action="store_true", help="no progress bar")

    ev = sub.add_parser("eval", help="KITTI errors, ATE and RPE of an estimate against ground truth")
    ev.add_argument("est", type=Path, help="estimated poses (KITTI or TUM format)")
    ev.add_argument("gt", type=Path, help="ground-truth poses (KITTI or TUM format)")
    ev.add_argument("--json", type=Path, help="also write the metrics as JSON")
    ev.add_argument("--plot", type=Path, help="also write a top-view trajectory PNG")

    sub.add_parser("train", help="train TCKDD (options: kdd-warp train --help)", add_help=False)

    demo = sub.add_parser("demo", help="time voxel subsampling, radius and kNN search on a synthetic scan")
    demo.add_argument("--device", default="cpu", help="cpu or cuda")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--voxel", type=float, default=0.3, help="subsampling voxel (m)")
    demo.add_argument("--radius-factor", type=float, default=2.5, help="radius = factor x voxel (KPConv)")
    demo.add_argument("--max-neighbors", type=int, default=32)
    demo.add_argument("--k", type=int, default=16)
    demo.add_argument("--repeat", type=int, default=3, help="timed runs per op (after one warm-up)")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args, extra = parser.parse_known_args(argv)
    if args.command == "train":
        args.train_args = extra  # parsed by kdd_warp.models.train's own options
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    command = {"odometry": cmd_odometry, "eval": cmd_eval, "train": cmd_train, "demo": cmd_demo}[args.command]
    if args.command == "odometry":
        command = _odometry_command(parser, args)
    try:
        return command(args)
    except (ValueError, TypeError, FileNotFoundError, ImportError) as e:
        print(f"kdd-warp {args.command}: error: {e}", file=sys.stderr)
        return 2


def _print_metrics(m: dict) -> None:
    k, ate, rpe = m["kitti"], m["ate"], m["rpe"]
    print(f"KITTI ({k['segments']}): translation {k['translation_pct']:.3f} %, "
          f"rotation {k['rotation_deg_per_100m']:.4f} deg/100m")
    print(f"ATE (SE(3)-aligned): RMSE {ate['rmse']:.4f} m, max {ate['max']:.4f} m")
    print(f"RPE (1 frame): {rpe['translation_rmse']:.4f} m, {rpe['rotation_rmse_deg']:.4f} deg")


def cmd_eval(args) -> int:
    from .evaluation.metrics import read_poses, trajectory_metrics

    _, est = read_poses(args.est)
    _, gt = read_poses(args.gt)
    m = trajectory_metrics(gt, est)
    _print_metrics(m)
    if args.json:
        args.json.write_text(json.dumps(m, indent=2))
    if args.plot:
        from .evaluation.plots import plot_trajectories

        plot_trajectories(args.plot, est, gt, title=f"{args.est.name} vs {args.gt.name}")
    return 0


def _odometry_command(parser: argparse.ArgumentParser, args):
    """``cmd_batch`` for several sequences or ``--workers``/``--ray``; else ``cmd_odometry``, with one PATH/id."""
    if args.synthetic == bool(args.path):
        parser.error("odometry: give PATH [PATH ...] or --synthetic")
    ids = args.sequence or []
    if len(args.path) > 1 or len(ids) > 1 or args.workers is not None or args.ray is not None:
        if args.synthetic:
            parser.error("odometry: --workers and --ray batch the sequences given as PATHs, not --synthetic")
        return cmd_batch
    args.path = args.path[0] if args.path else None
    args.sequence = ids[0] if ids else None
    return cmd_odometry


def cmd_batch(args) -> int:
    """Every sequence with one config (``kdd_warp.batch.run_batch``); exit 1 when a sequence failed, 130 on Ctrl-C."""
    from .batch import run_batch, sources_from

    config = None
    if args.config:
        from .odometry.config import OdometryConfig

        config = OdometryConfig.load_yaml(args.config)
    sources = sources_from(args.path, args.sequence, args.columns)
    try:
        results = run_batch(sources, args.out, config, args.device, workers=args.workers, address=args.ray,
                            max_frames=args.frames, save_map=None if args.save_map is None else str(args.save_map),
                            progress=not args.no_progress)
    except KeyboardInterrupt:
        print(f"kdd-warp odometry: interrupted; what finished is in {args.out / 'batch.csv'}", file=sys.stderr)
        return 130
    print(f"{'sequence':<16}{'status':<10}{'frames':>7}{'frames/s':>10}{'KITTI %':>9}{'ATE m':>9}{'lost':>6}"
          "  front-end")
    for r in results:
        figures = [f"{v:>{w}.{p}f}" if v is not None else f"{'-':>{w}}" for v, w, p in
                   ((r.fps, 10, 2), (r.kitti_translation_pct, 9, 3), (r.ate_rmse_m, 9, 4))]
        print(f"{r.name:<16}{r.status:<10}{r.frames or 0:>7}{''.join(figures)}{r.lost_frames or 0:>6}  "
              f"{r.front_end or '-'}" + (f"  {r.error}" if r.error else ""))
    print(f"results in {args.out}/<sequence>/, table {args.out / 'batch.csv'}, plot {args.out / 'batch.png'}")
    return 0 if all(r.status == "ok" for r in results) else 1


def cmd_odometry(args) -> int:
    from tqdm import tqdm

    from .datasets import open_sequence
    from .runner import run_sequence

    out = args.out
    if args.synthetic:
        from .datasets.synthetic import generate_sequence

        n = args.frames or 30
        t0 = time.perf_counter()
        path = generate_sequence(out / "synthetic", n_frames=n, seed=args.seed,
                                 motion_distortion=not args.no_distortion, range_noise=args.range_noise,
                                 device=args.device)
        print(f"generated {n} synthetic frames in {path} ({time.perf_counter() - t0:.1f} s)")
        sequence = open_sequence(path)
    else:
        sequence = open_sequence(args.path, args.sequence, args.columns)
    if len(sequence) == 0:
        raise ValueError(f"no scans found in {args.path}")
    config = None
    if args.config:
        from .odometry.config import OdometryConfig

        config = OdometryConfig.load_yaml(args.config)

    n = len(sequence) if args.frames is None else min(args.frames, len(sequence))
    with tqdm(total=n, unit="frame", disable=args.no_progress, dynamic_ncols=True) as bar:
        summary = run_sequence(sequence, out, config, args.device, max_frames=n,
                               on_frame=lambda i, n: bar.update(), save_map=args.save_map)
    if "metrics" in summary:
        _print_metrics(summary["metrics"])
    print(f"{summary['frames']} frames in {summary['wall_s']:.1f} s ({summary['fps']:.2f} frames/s), "
          f"map {summary['map_memory_bytes'] / 2**20:.1f} MiB; results in {out}")
    return 0


def cmd_train(args) -> int:
    try:
        from .models import train
    except ImportError as e:
        raise ImportError(f"kdd-warp train needs kdd_warp.models.train, which is not available ({e})") from e
    parser = argparse.ArgumentParser(prog="kdd-warp train", description="train TCKDD")
    train.add_arguments(parser)
    result = train.run(parser.parse_args(args.train_args))
    return result if isinstance(result, int) else 0


def cmd_demo(args) -> int:
    import numpy as np
    import torch

    from . import grid_subsample, knn, radius_neighbors
    from .datasets.synthetic import SyntheticScene, simulate_scan

    t0 = time.perf_counter()
    scene = SyntheticScene(seed=args.seed, n_frames=1)
    frame = simulate_scan(scene, scene.trajectory.poses(scene.frame_time(0))[0], device=args.device)
    print(f"synthetic scan: {frame.points.shape[0]} points ({time.perf_counter() - t0:.2f} s incl. scene)")
    points = torch.from_numpy(frame.points).to(args.device)

    def timed(fn):
        fn()  # warm-up (kernel compilation, grid allocation)
        runs = []
        for _ in range(args.repeat):
            if points.is_cuda:
                torch.cuda.synchronize()
            t = time.perf_counter()
            result = fn()
            if points.is_cuda:
                torch.cuda.synchronize()
            runs.append(time.perf_counter() - t)
        return result, float(np.median(runs))

    (sub, _, _), t_sub = timed(lambda: grid_subsample(points, args.voxel))
    radius = args.radius_factor * args.voxel
    (_, counts), t_radius = timed(lambda: radius_neighbors(sub, sub, radius, args.max_neighbors, return_counts=True))
    (_, dist), t_knn = timed(lambda: knn(sub, points, args.k))
    n, m = points.shape[0], sub.shape[0]
    print(f"{'op':<44}{'median ms':>11}{'Mqueries/s':>12}  result")
    rows = [
        (f"grid_subsample voxel={args.voxel:g} ({n} pts)", t_sub, n, f"{m} points kept"),
        (f"radius_neighbors r={radius:g} H={args.max_neighbors} ({m} pts)", t_radius, m,
         f"mean {counts.float().mean().item():.1f} neighbours in radius"),
        (f"knn k={args.k} ({m} queries, {n} supports)", t_knn, m,
         f"mean k-th distance {dist[:, -1].mean().item():.3f} m"),
    ]
    for name, t, count, result in rows:
        print(f"{name:<44}{t * 1e3:>11.2f}{count / t / 1e6:>12.2f}  {result}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
