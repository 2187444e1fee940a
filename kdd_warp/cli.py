"""``kdd-warp``: run odometry on a sequence, evaluate trajectories, train, print configs, demo the neighbour search.

The CLI only composes library calls; heavy modules are imported inside the commands so that
``kdd-warp --help`` is instant and commands work as soon as their modules exist. Error contract: a user's mistake
prints one line ``kdd-warp <command>: error: ...`` naming the file or argument and exits with 2, never a traceback;
a run that stops part-way writes the results of the frames done and says so (``docs/cli.md``).
"""

from __future__ import annotations

import argparse
import os
import pickle
import sys
import time
from pathlib import Path

from . import __version__
from .odometry.config import MODES
from .summary import FrontEndSummary, RunSummary

# What a user's mistake raises inside the library: reported in one line, exit 2 (KDD_WARP_DEBUG=1 re-raises).
USER_ERRORS = (ValueError, TypeError, OSError, ImportError, EOFError, RuntimeError, pickle.UnpicklingError)


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line: ``prog: error: message (see prog --help)``, exit 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _count(minimum: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an int >= {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be an int >= {minimum}, got {value}")
        return value

    return parse


def _float_in(low: float | None, inclusive: bool = False):
    """An argparse type: a finite float above ``low`` (at or above it when ``inclusive``; any when ``low`` is None)."""
    bound = "" if low is None else f" {'>=' if inclusive else '>'} {low:g}"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number{bound}, got {text!r}") from None
        if not abs(value) < float("inf") or (low is not None and (value < low or (value == low and not inclusive))):
            raise argparse.ArgumentTypeError(f"must be a finite number{bound}, got {text}")
        return value

    return parse


_positive_float, _non_negative_float, _finite_float = _float_in(0.0), _float_in(0.0, inclusive=True), _float_in(None)


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="kdd-warp", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"kdd-warp {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    odo = sub.add_parser("odometry", help="run KDD odometry on sequences (or a generated synthetic one)")
    odo.add_argument("path", nargs="*", type=Path, help="KITTI sequences or folders of scans (several: a batch)")
    odo.add_argument("--synthetic", action="store_true", help="generate a synthetic sequence and run on it")
    odo.add_argument("--sequence", nargs="+", help="KITTI sequence ids when PATH is a dataset root with sequences/")
    odo.add_argument("--workers", type=_count(1), help="batch on a local Ray with N CPUs (needs kdd-warp[ray])")
    odo.add_argument("--ray", metavar="ADDRESS", help="batch on the Ray cluster at ADDRESS (e.g. auto, host:6379)")
    odo.add_argument("--per-gpu", type=_count(1), metavar="K",
                     help="batch: each task (each device) steps K sequences together in one BatchOdometry")
    odo.add_argument("--tasks-per-gpu", type=_count(1), metavar="P",
                     help="batch on Ray with --device cuda: P tasks share each GPU (num_gpus=1/P)")
    odo.add_argument("--columns", type=_count(3), default=4, help="float32 values per point in .bin scans (default 4)")
    odo.add_argument("--frames", type=_count(1), help="process at most N frames (synthetic: generate N, default 30)")
    odo.add_argument("--seed", type=int, default=0, help="synthetic scene seed")
    odo.add_argument("--no-distortion", action="store_true", help="synthetic: no motion distortion")
    odo.add_argument("--range-noise", type=_non_negative_float, default=0.02, help="synthetic: range noise sigma (m)")
    odo.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    odo.add_argument("--config", type=Path, help="OdometryConfig YAML (kdd-warp config --dump writes a template)")
    odo.add_argument("--mode", choices=MODES, help="front-end, overriding the config's mode (default: auto)")
    odo.add_argument("--out", type=Path, default=Path("results"),
                     help="results root: each run writes OUT/<date_time>/ and links OUT/latest (default ./results)")
    odo.add_argument("--save-map", type=Path, help="also export the final local map as PLY (e.g. map.ply)")
    odo.add_argument("--no-progress", action="store_true", help="no progress bar")

    ev = sub.add_parser("eval", help="KITTI errors, ATE and RPE of an estimate against ground truth")
    ev.add_argument("est", type=Path, help="estimated poses (KITTI or TUM format)")
    ev.add_argument("gt", type=Path, help="ground-truth poses (KITTI or TUM format)")
    ev.add_argument("--align", choices=("se3", "sim3", "none"), default="se3",
                    help="ATE alignment of the estimate onto the ground truth (default se3)")
    ev.add_argument("--correct-scale", action="store_true", help="align with scale (the same as --align sim3)")
    ev.add_argument("--t-max-diff", type=_non_negative_float, default=0.01,
                    help="TUM files: match poses whose timestamps differ by at most this (s, default 0.01)")
    ev.add_argument("--t-offset", type=_finite_float, default=0.0,
                    help="TUM files: seconds added to the estimate's timestamps before matching")
    ev.add_argument("--json", type=Path, help="also write the metrics as JSON")
    ev.add_argument("--plot", type=Path, help="also write a top-view PNG of the trajectory coloured by its error")
    ev.add_argument("--force", action="store_true", help="overwrite an existing --json or --plot file")

    sub.add_parser("train", help="train TCKDD (options: kdd-warp train --help)", add_help=False)

    cfg = sub.add_parser("config", help="print the default odometry config (--dump) or check a config file")
    cfg.add_argument("file", nargs="?", type=Path, help="a config YAML to check; prints the config it gives")
    cfg.add_argument("--dump", action="store_true", help="print the default config as YAML (a template)")

    demo = sub.add_parser("demo", help="time voxel subsampling, radius and kNN search on a synthetic scan")
    demo.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--voxel", type=_positive_float, default=0.3, help="subsampling voxel (m)")
    demo.add_argument("--radius-factor", type=_positive_float, default=2.5, help="radius = factor x voxel (KPConv)")
    demo.add_argument("--max-neighbors", type=_count(1), default=32)
    demo.add_argument("--k", type=_count(1), default=16)
    demo.add_argument("--repeat", type=_count(1), default=3, help="timed runs per op (after one warm-up)")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args, extra = parser.parse_known_args(argv)
    if args.command == "train":
        args.train_args = extra  # parsed by kdd_warp.models.train's own options
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    commands = {"odometry": cmd_odometry, "eval": cmd_eval, "train": cmd_train, "config": cmd_config,
                "demo": cmd_demo}
    prefix = f"kdd-warp {args.command}"
    try:
        if args.command == "odometry":
            commands["odometry"] = _odometry_command(args)
        return commands[args.command](args)
    except KeyboardInterrupt:
        print(f"{prefix}: interrupted{_partial(args)}", file=sys.stderr)
        return 130
    except USER_ERRORS as e:
        if os.environ.get("KDD_WARP_DEBUG"):
            raise
        from .runner import RunStopped

        partial = f"; results of the {e.summary.frames} frames done written to {e.out}" \
            if isinstance(e, RunStopped) else ""
        print(f"{prefix}: error: {_one_line(e)}{partial}", file=sys.stderr)
        return 2


def _one_line(error: BaseException) -> str:
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    return lines[0] if lines else type(error).__name__


def _partial(args) -> str:
    run = getattr(args, "run_dir", None)
    return f"; results of the frames done written to {run}" if run is not None and (run / "summary.json").is_file() \
        else ""


def check_device(device: str, argument: str = "--device") -> str:
    """``device`` as given, or a ``ValueError`` saying why it cannot run here (``_checks.check_device``, imported
    here so that the CLI starts without torch)."""
    from ._checks import check_device as check

    check(argument, device)
    return device


def check_checkpoint(path: str | Path, what: str) -> None:
    """A ``ValueError`` unless ``path`` is a file in ``torch.save``'s format (a zip archive)."""
    import zipfile

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{what} {path}: no such checkpoint file")
    if not zipfile.is_zipfile(path):
        raise ValueError(f"{what} {path}: not a PyTorch checkpoint (torch.save writes a zip archive)")


def _input_file(path: Path, argument: str) -> Path:
    if path.is_dir():
        raise ValueError(f"{argument} {path}: is a folder; pass a pose file")
    if not path.is_file():
        raise ValueError(f"{argument} {path}: no such file")
    return path


def _output_file(path: Path | None, argument: str, suffix: str, force: bool) -> Path | None:
    if path is None:
        return None
    if path.is_dir():
        raise ValueError(f"{argument} {path}: is a folder; give a file name such as {path / ('metrics' + suffix)}")
    if path.suffix.lower() != suffix:
        raise ValueError(f"{argument} {path}: expected a {suffix} file name")
    if not path.parent.is_dir():
        raise ValueError(f"{argument} {path}: the folder {path.parent} does not exist")
    if path.exists() and not force:
        raise ValueError(f"{argument} {path}: exists already; pass --force to overwrite it, or choose another name")
    return path


def _print_metrics(m: dict) -> None:
    k, ate, rpe = m["kitti"], m["ate"], m["rpe"]
    if k["translation_pct"] is None:
        print(f"KITTI: not computed ({k['reason']})")
    else:
        print(f"KITTI ({k['segments']}): translation {k['translation_pct']:.3f} %, "
              f"rotation {k['rotation_deg_per_100m']:.4f} deg/100m")
    print(f"ATE ({ate['align']}-aligned): RMSE {ate['rmse']:.4f} m, max {ate['max']:.4f} m")
    print(f"RPE (1 frame): {rpe['translation_rmse']:.4f} m, {rpe['rotation_rmse_deg']:.4f} deg")


def cmd_eval(args) -> int:
    from .evaluation.metrics import associate, read_poses, trajectory_metrics
    from .summary import write_json

    align = "sim3" if args.correct_scale else args.align
    json_path = _output_file(args.json, "--json", ".json", args.force)
    plot_path = _output_file(args.plot, "--plot", ".png", args.force)
    est_times, est = read_poses(_input_file(args.est, "EST"))
    gt_times, gt = read_poses(_input_file(args.gt, "GT"))
    if est_times is not None and gt_times is not None:
        i_est, i_gt = associate(est_times, gt_times, args.t_max_diff, args.t_offset)
        if i_est.size < 2:
            raise ValueError(f"only {i_est.size} of the {len(est)} poses of {args.est} have a pose of {args.gt} within "
                             f"--t-max-diff {args.t_max_diff:g} s (--t-offset {args.t_offset:g} s)")
        print(f"matched {i_est.size} of {len(est)} estimated poses by timestamp (max diff {args.t_max_diff:g} s)")
        est, gt = est[i_est], gt[i_gt]
    elif len(est) != len(gt):
        raise ValueError(f"{args.gt} has {len(gt)} poses but {args.est} has {len(est)} (matched by index: KITTI "
                         "files have no timestamps)")
    m = trajectory_metrics(gt, est, align)
    _print_metrics(m)
    if json_path:
        write_json(json_path, m)
        print(f"metrics written to {json_path}")
    if plot_path:
        from .evaluation.plots import plot_trajectories

        plot_trajectories(plot_path, est, gt, title=f"{args.est.name} vs {args.gt.name}", align=align)
        print(f"plot written to {plot_path}")
    return 0


def _odometry_config(args):
    """The config of ``--config`` and ``--mode``, its checkpoint checked."""

    from .odometry.config import OdometryConfig

    if args.config and not args.config.is_file():
        raise ValueError(f"--config {args.config}: no such file")
    config = OdometryConfig.load_yaml(args.config) if args.config else OdometryConfig(mode=args.mode or "auto")
    if args.mode and config.front_end.mode != args.mode:
        config = config.replace(mode=args.mode)
    front_end = config.front_end
    if front_end.resolved_mode() == "tckdd":
        what = f"model_path in {args.config}" if front_end.model_path and args.config else "the TCKDD weights"
        check_checkpoint(front_end.weights_path, what)
    return config


def _odometry_command(args):
    """``cmd_batch`` for several sequences or ``--workers``/``--ray``; else ``cmd_odometry``, with one PATH/id."""
    if args.synthetic and args.path:
        raise ValueError(f"give PATH or --synthetic, not both (got --synthetic and {' '.join(map(str, args.path))})")
    if not args.synthetic and not args.path:
        raise ValueError("give a sequence folder PATH, or --synthetic for a generated sequence")
    ids = args.sequence or []
    if len(args.path) > 1 or len(ids) > 1 or args.workers is not None or args.ray is not None \
            or args.per_gpu is not None:
        if args.synthetic:
            raise ValueError("--workers, --ray and --per-gpu batch the sequences given as PATHs, not --synthetic")
        return cmd_batch
    args.path = args.path[0] if args.path else None
    args.sequence = ids[0] if ids else None
    return cmd_odometry


def cmd_batch(args) -> int:
    """Every sequence with one config (``kdd_warp.batch.run_batch``) into a new results folder (as a single run);
    exit 1 when a sequence failed, 130 on Ctrl-C."""
    from .batch import run_batch, sources_from
    from .runner import results_dir

    device = check_device(args.device)
    config = _odometry_config(args)
    sources = sources_from(args.path, args.sequence, args.columns)
    save_map = None if args.save_map is None else str(args.save_map)
    args.run_dir = out = results_dir(args.out)
    print(f"results in {out}")
    try:
        results = run_batch(sources, out, config, device, workers=args.workers, address=args.ray,
                            max_frames=args.frames, save_map=save_map, progress=not args.no_progress,
                            per_gpu=args.per_gpu, tasks_per_gpu=args.tasks_per_gpu)
    except KeyboardInterrupt:
        print(f"kdd-warp odometry: interrupted; what finished is in {out / 'batch.csv'}", file=sys.stderr)
        return 130
    print(f"{'sequence':<16}{'status':<10}{'frames':>7}{'frames/s':>10}{'KITTI %':>9}{'ATE m':>9}{'lost':>6}"
          "  front-end")
    for r in results:
        figures = [f"{v:>{w}.{p}f}" if v is not None else f"{'-':>{w}}" for v, w, p in
                   ((r.fps, 10, 2), (r.kitti_translation_pct, 9, 3), (r.ate_rmse_m, 9, 4))]
        print(f"{r.name:<16}{r.status:<10}{r.frames or 0:>7}{''.join(figures)}{r.lost_frames or 0:>6}  "
              f"{r.front_end or '-'}" + (f"  {r.error}" if r.error else ""))
    if args.per_gpu is not None:
        cards = {}
        for r in results:
            if r.card_fps is not None:
                cards.setdefault((r.card_fps, r.drives), []).append(r.name)
        for (fps, drives), names in cards.items():
            print(f"{drives} sequences together ({', '.join(names)}): {fps:.2f} frames/s aggregate on one device")
    print(f"results in {out}/<sequence>/, table {out / 'batch.csv'}, plot {out / 'batch.png'}")
    return 0 if all(r.status == "ok" for r in results) else 1


def cmd_odometry(args) -> int:
    """One sequence (or ``--synthetic``: the generated sequence of these parameters, written once to the cache and
    linked from the run folder); exit 1 when no frame was tracked."""
    from tqdm import tqdm

    from .datasets import open_sequence
    from .runner import results_dir, run_sequence
    from .summary import check_map_path

    device = check_device(args.device)
    config = _odometry_config(args)
    if args.save_map is not None:
        check_map_path(args.save_map)
    if args.synthetic:
        from .datasets.synthetic import cached_sequence

        n = args.frames or 30
        t0 = time.perf_counter()
        path, generated = cached_sequence(n_frames=n, seed=args.seed, motion_distortion=not args.no_distortion,
                                          range_noise=args.range_noise, device=device)
        print(f"generated {n} synthetic frames in {path} ({time.perf_counter() - t0:.1f} s)" if generated
              else f"synthetic frames: {path} (generated by an earlier run)")
        sequence = open_sequence(path)
        args.run_dir = out = results_dir(args.out)
        _link(out / "synthetic", path)
    else:
        sequence = open_sequence(args.path, args.sequence, args.columns)
        if len(sequence) == 0:
            raise ValueError(f"no scans found in {args.path}")
        sequence[0]  # an unreadable first scan fails before a results folder is made
        args.run_dir = out = results_dir(args.out)
    n = len(sequence) if args.frames is None else min(args.frames, len(sequence))
    print(f"results in {out}")
    with tqdm(total=n, unit="frame", disable=args.no_progress, dynamic_ncols=True, desc="odometry") as bar, \
            _CompileNotice(bar if not args.no_progress else None):
        def on_frame(i: int, total: int) -> None:
            bar.set_description("odometry", refresh=False)
            bar.update()

        summary = run_sequence(sequence, out, config, device, max_frames=n, on_frame=on_frame,
                               save_map=args.save_map)
    if summary.metrics:
        _print_metrics(summary.metrics)
    print(f"{summary.frames} frames in {summary.wall_s:.1f} s: {_speed(summary)}; "
          f"map {summary.map_memory_bytes / 2**20:.1f} MiB; results in {out}")
    if fe := summary.front_end:
        print(_front_end_line(fe))
    if summary.lost_frames:
        unread = f", {len(summary.bad_frames)} of them unreadable" if summary.bad_frames else ""
        lost = len(summary.lost_frames)
        print(f"{_plural(lost, 'frame')} lost (constant-velocity poses{unread}): see {out / 'summary.json'}")
    if summary.tracked_frames == 0:
        print(f"kdd-warp odometry: error: no frame was tracked (all {summary.frames} lost); "
              f"see {out / 'summary.json'}", file=sys.stderr)
        return 1
    return 0


def _link(link: Path, target: Path) -> None:
    """``link`` -> ``target`` (a symlink; a text file holding the path where symlinks are not possible)."""
    try:
        link.symlink_to(target.resolve(), target_is_directory=True)
    except OSError:
        link.with_suffix(".txt").write_text(f"{target.resolve()}\n")


def _plural(count: int, noun: str, plural: str | None = None) -> str:
    return f"{count} {noun if count == 1 else plural or noun + 's'}"


def _frames(indices: list[int]) -> str:
    shown = ", ".join(map(str, indices[:6])) + (", ..." if len(indices) > 6 else "")
    return f"frame{'s' if len(indices) > 1 else ''} {shown}"


def _speed(summary: RunSummary) -> str:
    """The frames/s of a run's summary and the frames it leaves out, in words."""
    warm, fps = summary.warmup_frames, summary.fps
    how = "compiling them on this first run" if summary.compiled_kernels else "from the kernel cache"
    if fps is None:
        return f"every frame loaded Warp kernels ({how}), so no steady frames/s"
    if not warm:
        return f"{fps:.2f} frames/s"
    steady = summary.frames - len(warm)
    return (f"{fps:.2f} frames/s over the {_plural(steady, 'frame')} that loaded no Warp kernels ({_frames(warm)} "
            f"loaded them in {summary.warmup_s:.1f} s, {how})")


FRONT_ENDS = {"fpfh": "FPFH", "tckdd": "TCKDD"}


def _front_end_line(fe: FrontEndSummary) -> str:
    """What the front-ends did (``KDDOdometry.front_end_summary``), in words."""
    ran = ", ".join(f"{FRONT_ENDS.get(name, name)} on {_plural(count, 'sweep')}" for name, count in fe.runs.items())
    when = "every sweep" if fe.schedule == "always" else \
        f"the first motion and the sweeps in doubt ({fe.doubts} here)"
    unexplained = ", ".join(map(str, fe.unexplained)) or "none"
    return (f"front-end: {fe.mode} mode, guesses on {when}: {ran or 'no front-end ran'}; "
            f"{_plural(fe.guesses_taken, 'guess', 'guesses')} taken; unexplained frames: {unexplained}")


class _CompileNotice:
    """While a run goes, says that Warp is compiling kernels whenever its kernel cache changes (a compilation
    started: a first run with this code), on the progress bar or, without one, once as a line."""

    def __init__(self, bar, interval: float = 0.25):
        self.bar, self.interval = bar, interval

    def __enter__(self):
        import threading

        import warp as wp

        from . import _warp

        _warp.init()
        self._cache, self._read = wp.config.kernel_cache_dir, _warp.kernel_cache_stamp
        self._stamp = self._read()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()
        return self

    def _watch(self) -> None:
        said = False
        while not self._stop.wait(self.interval):
            stamp = self._read()
            if stamp == self._stamp:
                continue
            self._stamp = stamp
            if self.bar is not None:
                self.bar.set_description("compiling Warp kernels (first run; cached afterwards)")
            elif not said:
                print(f"compiling Warp kernels (a first run with this code; cached in {self._cache})", flush=True)
                said = True

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def cmd_config(args) -> int:
    import yaml

    from .odometry.config import OdometryConfig

    if args.file is not None:
        if not args.file.is_file():
            raise ValueError(f"{args.file}: no such file")
        config = OdometryConfig.load_yaml(args.file)
        values = config.replace(mode=config.front_end.resolved_mode()).to_dict()
    elif args.dump:
        values = OdometryConfig().to_dict()
    else:
        raise ValueError("pass --dump (the defaults) or a config file to check")
    print(yaml.safe_dump(values, sort_keys=False), end="")
    return 0


def cmd_train(args) -> int:
    try:
        from .models import train
    except ImportError as e:
        raise ImportError(f"kdd-warp train needs kdd_warp.models.train, which is not available ({e})") from e
    parser = _Parser(prog="kdd-warp train", description="train TCKDD")
    train.add_arguments(parser)
    options = parser.parse_args(args.train_args)
    check_device(options.device)
    if options.resume is not None:
        check_checkpoint(options.resume, "--resume")
    result = train.run(options)
    return result if isinstance(result, int) else 0


def cmd_demo(args) -> int:
    import numpy as np
    import torch

    from . import grid_subsample, knn, radius_neighbors
    from .datasets.synthetic import SyntheticScene, simulate_scan

    device = check_device(args.device)
    t0 = time.perf_counter()
    scene = SyntheticScene(seed=args.seed, n_frames=1)
    frame = simulate_scan(scene, scene.trajectory.poses(scene.frame_time(0))[0], device=device)
    print(f"synthetic scan: {frame.points.shape[0]} points ({time.perf_counter() - t0:.2f} s incl. scene)")
    points = torch.from_numpy(frame.points).to(device)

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
