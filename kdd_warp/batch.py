"""Batch odometry: many sequences, one :func:`~kdd_warp.runner.run_sequence` each, as Ray tasks (or in this process).

:func:`run_batch` runs every :class:`SequenceSource` with the same :class:`OdometryConfig`: one Ray task per sequence
(``num_gpus=1`` on CUDA, or a share of one with ``tasks_per_gpu``; ``num_cpus=1`` otherwise; a task whose worker
dies is retried once), on a local Ray started with ``workers`` CPUs, on the cluster at ``address``, on the Ray this
process is already connected to, or, with none of these, one after the other here (Ray not needed). Sequence ``s``
writes exactly what a single run writes into ``out/<s.name>/``; the batch adds ``batch.csv``/``batch.json`` (one row
per sequence, rewritten as each one ends) and ``batch.png``. A failing sequence becomes a ``"failed"`` row with its
error and the others go on; Ctrl-C cancels what is still running, writes the table of what finished and re-raises
``KeyboardInterrupt``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import time
import traceback
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from ._checks import parse_device
from .datasets.frame import Sequence
from .odometry.config import OdometryConfig
from .summary import MAP_SUFFIXES, RunSummary, finite

RAY_EXTRA = "batch runs on Ray need Ray: pip install 'kdd-warp[ray]'"
TABLE_FILES = ("batch.csv", "batch.json", "batch.png")

Report = Callable[[str, int, int], None]  # (sequence name, frames done, frames to run)


@dataclass
class SequenceSource:
    """One sequence of a batch: a folder that :func:`~kdd_warp.datasets.open_sequence` reads (``kitti_id``: a
    sequence under a KITTI dataset root), written to ``out/<name>/`` (default: ``kitti_id`` or the folder's name).
    Subclass it and override :meth:`open` to batch another reader (it must pickle, for Ray)."""

    path: Path
    kitti_id: str | None = None
    name: str | None = None
    columns: int = 4

    def __post_init__(self):
        if not isinstance(self.path, (str, os.PathLike)):
            raise TypeError(f"a sequence path must be a str or Path, got {type(self.path).__name__}")
        self.path = Path(self.path).expanduser().resolve()  # Ray workers do not share this process's cwd
        if self.name is None:
            self.name = self.kitti_id or self.path.name
        if not self.name or self.name in (".", "..") or "/" in self.name or os.sep in self.name \
                or self.name in TABLE_FILES:
            raise ValueError(f"{self.name!r} is not a usable output folder name for {self.path}")

    def open(self) -> Sequence:
        from .datasets import open_sequence

        return open_sequence(self.path, self.kitti_id, self.columns)


@dataclass
class SequenceResult:
    """One row of the batch table. ``status``: ``"ok"``, ``"failed"`` (``error`` says why; ``traceback`` for
    exceptions in the run) or ``"cancelled"`` (stopped by Ctrl-C). ``attempts``: the runs started (2 after a retry;
    0: unknown). The figures come from the run's ``summary`` (None when it has none, e.g. no ground truth); with
    ``per_gpu``, ``drives`` is how many sequences stepped together in its ``BatchOdometry`` and ``card_fps`` their
    aggregate frames/s on the one device (``fps`` is then this sequence's own rate)."""

    name: str
    path: str
    out: str
    status: str = "ok"
    error: str | None = None
    frames: int | None = None
    wall_s: float | None = None
    fps: float | None = None
    kitti_translation_pct: float | None = None
    kitti_rotation_deg_per_100m: float | None = None
    kitti_segments: str | None = None
    ate_rmse_m: float | None = None
    lost_frames: int | None = None
    bad_frames: int | None = None
    front_end: str | None = None
    front_end_runs: str | None = None
    guesses_taken: int | None = None
    doubts: int | None = None
    unexplained_frames: int | None = None
    device: str | None = None
    drives: int | None = None
    card_fps: float | None = None
    attempts: int = 0
    traceback: str | None = None
    summary: RunSummary | None = None

    def take_summary(self, summary: RunSummary, config: OdometryConfig) -> None:
        """Fill the figures from ``run_sequence``'s summary: ``lost_frames``/``bad_frames`` count its lists (lost:
        constant-velocity poses; bad: unreadable scans, lost too). ``front_end``: the mode that ran, from the
        summary's ``front_end`` (else the config's), with its ``runs`` per front-end (``"fpfh:3"``), guesses taken,
        sweeps in doubt and unexplained frames."""
        self.summary = summary
        self.frames, self.wall_s, self.fps = summary.frames, summary.wall_s, summary.fps
        self.device = summary.device
        self.lost_frames, self.bad_frames = len(summary.lost_frames), len(summary.bad_frames)
        front = summary.front_end
        self.front_end = config.front_end.resolved_mode() if front is None else front.mode
        if front is not None:
            self.front_end_runs = " ".join(f"{k}:{v}" for k, v in front.runs.items()) or None
            self.guesses_taken, self.doubts = front.guesses_taken, front.doubts
            self.unexplained_frames = len(front.unexplained)
        metrics = summary.metrics
        if metrics:
            kitti = metrics["kitti"]
            self.kitti_translation_pct = finite(kitti["translation_pct"])
            self.kitti_rotation_deg_per_100m = finite(kitti["rotation_deg_per_100m"])
            self.kitti_segments = kitti.get("segments")
            self.ate_rmse_m = finite(metrics["ate"]["rmse"])

    @classmethod
    def columns(cls) -> list[str]:
        """The table's columns: every field but ``traceback`` and ``summary``."""
        return [f.name for f in dataclasses.fields(cls) if f.name not in ("traceback", "summary")]

    def row(self) -> dict:
        return {name: getattr(self, name) for name in self.columns()}


def sources_from(paths: Iterable[Path | str], kitti_ids: Iterable[str | int] | None = None,
                 columns: int = 4) -> list[SequenceSource]:
    """The batch of the CLI: each path a sequence, or with ``kitti_ids`` those sequences of one KITTI dataset root."""
    paths = list(paths)
    if kitti_ids is None:
        return [SequenceSource(p, columns=columns) for p in paths]
    if len(paths) != 1:
        raise ValueError(f"KITTI sequence ids need exactly one dataset root, got {len(paths)} paths")
    return [SequenceSource(paths[0], f"{k:02d}" if isinstance(k, int) else str(k), columns=columns) for k in kitti_ids]


def group_sequences(lengths: Iterable[int], per_group: int) -> list[list[int]]:
    """The sequences (by index) in groups of ``per_group`` that step together: the longest first, so each group's
    sequences end close together (a group lasts as long as its longest one)."""
    order = sorted(range(len(lengths := list(lengths))), key=lambda i: -lengths[i])
    return [order[i:i + per_group] for i in range(0, len(order), per_group)]


def run_batch(sources: Iterable[SequenceSource | Path | str], out: Path | str, config: OdometryConfig | None = None,
              device: str = "cpu", workers: int | None = None, address: str | None = None,
              max_frames: int | None = None, save_map: str | None = None, progress: bool = True,
              on_result: Callable[[SequenceResult], None] | None = None,
              per_gpu: int | None = None, tasks_per_gpu: int | None = None) -> list[SequenceResult]:
    """Run odometry on every source with one config; returns one :class:`SequenceResult` per source, in order.

    ``workers``: start a local Ray with that many CPUs; ``address``: join that Ray cluster (``"auto"``, a GCS
    ``host:port`` or ``ray://host:10001`` with ``ray[client]``); neither: use this process's Ray if it is
    initialised, else run the sequences one after the other in this process. On a cluster every node needs
    kdd_warp and must see the inputs and ``out`` at the same paths. ``max_frames`` caps each sequence;
    ``save_map`` (a file name such as ``map.ply``) exports each final map into its sequence's folder.
    ``on_result`` is called in this process as each sequence ends. A single tqdm bar counts the frames of all
    sequences (``progress=False``: none). ``per_gpu``: each task (each run here without Ray) steps that many
    sequences together in one :class:`~kdd_warp.odometry.batch.BatchOdometry` on its device
    (:func:`~kdd_warp.batch_runner.run_sequences`), grouped longest first (:func:`group_sequences`: this process
    opens each sequence to count its frames). ``tasks_per_gpu``: on Ray with CUDA, that many tasks share a GPU
    (``num_gpus=1/P``): one task's host work leaves its card mostly idle (``bench/RESULTS.md``).
    """
    if isinstance(sources, (str, os.PathLike, SequenceSource)):
        raise TypeError("sources must be a list of paths or SequenceSources, not one of them")
    sources = [s if isinstance(s, SequenceSource) else SequenceSource(s) for s in sources]
    _check_batch(sources, out, config, device, workers, address, max_frames, save_map, per_gpu, tasks_per_gpu)
    out = Path(out).expanduser().resolve()
    out.mkdir(parents=True, exist_ok=True)
    config = config if config is not None else OdometryConfig()
    task = dict(out_root=out, config=config, device=device, max_frames=max_frames, save_map=save_map)
    groups = [[s] for s in sources] if per_gpu is None else [
        [sources[i] for i in group] for group in group_sequences(_lengths(sources, max_frames), per_gpu)]
    ray = _ray() if workers is not None or address is not None or _ray_initialised() else None
    if tasks_per_gpu is not None and (ray is None or not device.startswith("cuda")):
        raise ValueError("tasks_per_gpu shares a GPU between Ray tasks: it needs Ray (workers, address or an "
                         "initialised Ray) and device='cuda'")
    if ray is None:
        return _Batch(sources, out, progress, on_result, {"device": device, "per_gpu": per_gpu}).serial(groups, task)
    started = _connect(ray, workers, address)
    try:
        if device.startswith("cuda") and ray.cluster_resources().get("GPU", 0) < 1:
            raise ValueError("--device cuda: the Ray cluster has no GPU")
        info = {"device": device, "workers": workers, "address": address,
                "cluster_cpus": ray.cluster_resources().get("CPU", 0), "per_gpu": per_gpu,
                "tasks_per_gpu": tasks_per_gpu}
        return _Batch(sources, out, progress, on_result, info).on_ray(ray, groups, task)
    finally:
        if started:
            ray.shutdown()


def task_resources(device: str, tasks_per_gpu: int | None = None) -> dict[str, float]:
    """A Ray task's resources: one CPU, and on CUDA one GPU, or ``1 / tasks_per_gpu`` of one."""
    if not device.startswith("cuda"):
        return {"num_cpus": 1}
    return {"num_cpus": 1, "num_gpus": 1 if tasks_per_gpu is None else 1 / tasks_per_gpu}


def _lengths(sources: list[SequenceSource], max_frames: int | None) -> list[int]:
    """Each sequence's frames to run, to group them (0 where it cannot be opened: its run reports why)."""
    lengths = []
    for s in sources:
        try:
            n = len(s.open())
        except Exception:  # noqa: BLE001 - the sequence's own run fails with the error
            n = 0
        lengths.append(n if max_frames is None else min(n, max_frames))
    return lengths


def _check_batch(sources, out, config, device, workers, address, max_frames, save_map, per_gpu,
                 tasks_per_gpu) -> None:
    if not sources:
        raise ValueError("the batch has no sequences")
    names = [s.name for s in sources]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ValueError(f"several sequences would write to the same folder: {duplicates} (give them names)")
    if not isinstance(out, (str, os.PathLike)):
        raise TypeError(f"out must be a str or Path, got {type(out).__name__}")
    if Path(out).exists() and not Path(out).is_dir():
        raise ValueError(f"out is an existing file, not a folder: {out}")
    if config is not None and not isinstance(config, OdometryConfig):
        raise TypeError(f"config must be an OdometryConfig, got {type(config).__name__}")
    if not isinstance(device, str):
        raise TypeError(f"device must be a str such as 'cpu' or 'cuda', got {type(device).__name__}")
    parse_device("device", device)
    if (workers is not None or address is not None) and device.startswith("cuda:"):
        raise ValueError("on Ray each task gets one GPU as 'cuda': pass device='cuda', not an index")
    if workers is not None and address is not None:
        raise ValueError("give workers (a local Ray) or address (a Ray cluster), not both")
    for name, value in (("workers", workers), ("max_frames", max_frames), ("per_gpu", per_gpu),
                        ("tasks_per_gpu", tasks_per_gpu)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, int)):
            raise TypeError(f"{name} must be an int, got {type(value).__name__}")
        if value is not None and value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    if address is not None and (not isinstance(address, str) or not address):
        raise ValueError(f"address must be a Ray address such as 'auto' or 'host:6379', got {address!r}")
    if save_map is not None and (not isinstance(save_map, str) or Path(save_map).name != save_map
                                 or Path(save_map).suffix.lower() not in MAP_SUFFIXES):
        raise ValueError(f"save_map must be a {'/'.join(MAP_SUFFIXES)} file name (written into each sequence's "
                         f"folder), got {save_map!r}")


def _ray():
    try:
        import ray
    except ImportError as e:
        raise ImportError(f"{RAY_EXTRA} ({e})") from e
    return ray


def _ray_initialised() -> bool:
    import sys

    ray = sys.modules.get("ray")
    return ray is not None and ray.is_initialized()


def _connect(ray, workers: int | None, address: str | None) -> bool:
    """Start or join Ray as asked; True when this call started the session (and so must shut it down)."""
    if ray.is_initialized():
        if workers is not None or address is not None:
            raise ValueError("Ray is already initialised in this process: leave workers and address unset to use it")
        return False
    if address is not None:
        ray.init(address=address)
    else:
        ray.init(num_cpus=workers, include_dashboard=False)
    return True


def run_source(source: SequenceSource, out_root: Path, config: OdometryConfig, device: str, max_frames: int | None,
               save_map: str | None, report: Report, attempt: int = 1) -> SequenceResult:
    """One sequence of a batch (a Ray task's body): ``run_sequence`` into ``out_root/<name>``; any exception of the
    run becomes a ``"failed"`` result instead of propagating (with the figures of the frames done when the run
    stopped part-way, :class:`~kdd_warp.runner.RunStopped`). ``attempt``: which run of this sequence this is."""
    from .runner import RunStopped, run_sequence

    out = out_root / source.name
    result = SequenceResult(source.name, str(source.path), str(out), attempts=attempt)
    try:
        out.mkdir(parents=True, exist_ok=True)  # where save_map goes, checked before the run
        sequence = source.open()
        n = len(sequence) if max_frames is None else min(max_frames, len(sequence))
        report(source.name, 0, n)
        summary = run_sequence(sequence, out, config, device, max_frames=n,
                               on_frame=lambda i, n: report(source.name, i + 1, n),
                               save_map=None if save_map is None else out / save_map)
    except Exception as e:  # the batch reports any failure of one sequence and goes on
        if isinstance(e, RunStopped):
            result.take_summary(e.summary, config)
        result.status, result.error, result.traceback = "failed", f"{type(e).__name__}: {e}", traceback.format_exc()
        return result
    result.take_summary(summary, config)
    return result


def run_group(sources: list[SequenceSource], out_root: Path, config: OdometryConfig, device: str,
              max_frames: int | None, save_map: str | None, report: Report, attempt: int = 1) -> list[SequenceResult]:
    """A group of a ``per_gpu`` batch (a Ray task's body): the sequences stepping together through one
    ``BatchOdometry`` (:func:`~kdd_warp.batch_runner.run_sequences`) into ``out_root/<name>``. A sequence that
    cannot be opened, or whose drive stops, becomes a ``"failed"`` result; an error of the whole group fails every
    sequence still running."""
    from .batch_runner import run_sequences

    results = {s.name: SequenceResult(s.name, str(s.path), str(out_root / s.name), attempts=attempt)
               for s in sources}

    def failed(name: str, error: str, trace: str | None = None) -> None:
        results[name].status, results[name].error, results[name].traceback = "failed", error, trace

    opened = []
    for s in sources:
        try:
            sequence = s.open()
            if len(sequence) == 0:
                raise ValueError("the sequence has no scans")
            sequence[0]  # noqa: B018 - a sequence whose first scan cannot be read fails, as a single run does
            opened.append((s, sequence))
            report(s.name, 0, len(sequence) if max_frames is None else min(max_frames, len(sequence)))
        except Exception as e:  # noqa: BLE001 - the group goes on without it
            failed(s.name, f"{type(e).__name__}: {e}", traceback.format_exc())
    if not opened:
        return [results[s.name] for s in sources]
    try:
        run = run_sequences([seq for _, seq in opened], [out_root / s.name for s, _ in opened], config, device,
                            max_frames, on_frame=lambda k, i, n: report(opened[k][0].name, i + 1, n),
                            save_map=save_map)
    except Exception as e:  # noqa: BLE001 - e.g. the batch cannot be built on this device
        for s, _ in opened:
            failed(s.name, f"{type(e).__name__}: {e}", traceback.format_exc())
    else:
        for (s, _), summary in zip(opened, run.summaries, strict=True):
            result = results[s.name]
            result.take_summary(summary, config)
            result.drives, result.card_fps = len(opened), run.fps
            if not summary.complete:
                failed(s.name, summary.stopped)
    return [results[s.name] for s in sources]


def _ray_task(sources: list[SequenceSource], progress, grouped: bool, **task) -> list[SequenceResult]:
    import ray

    try:  # counted before the run goes on, so that a worker dying soon after cannot lose the attempt
        attempt = max(ray.get([progress.start.remote(s.name) for s in sources], timeout=60))
    except ray.exceptions.RayError:  # no progress actor: the run matters more than its bar (attempts unknown)
        attempt = 0
    report = lambda *update: progress.update.remote(*update)  # noqa: E731
    if grouped:
        return run_group(sources, report=report, attempt=attempt, **task)
    return [run_source(sources[0], report=report, attempt=attempt, **task)]


class _Progress:
    """Ray actor the tasks report to: per sequence (frames done, frames to run) and how many runs started."""

    def __init__(self):
        self.frames: dict[str, tuple[int, int]] = {}
        self.starts: dict[str, int] = {}

    def start(self, name: str) -> int:
        self.starts[name] = self.starts.get(name, 0) + 1
        self.frames[name] = (0, 0)
        return self.starts[name]

    def update(self, name: str, done: int, total: int) -> None:
        self.frames[name] = (done, total)

    def snapshot(self) -> tuple[dict[str, tuple[int, int]], dict[str, int]]:
        return self.frames, self.starts


class _Batch:
    """The driver's side: results in source order, the table rewritten as each sequence ends, the progress bar."""

    def __init__(self, sources: list[SequenceSource], out: Path, progress: bool,
                 on_result: Callable[[SequenceResult], None] | None, info: dict):
        from tqdm import tqdm

        self.sources, self.out, self.on_result, self.info = sources, out, on_result, info
        self.results: dict[str, SequenceResult] = {}
        self.frames: dict[str, tuple[int, int]] = {}
        self.bar = tqdm(total=0, unit="frame", disable=not progress, dynamic_ncols=True)
        self.start = time.perf_counter()

    def serial(self, groups: list[list[SequenceSource]], task: dict) -> list[SequenceResult]:
        def report(name: str, done: int, total: int) -> None:
            self.frames[name] = (done, total)
            self._refresh()

        try:
            for group in groups:
                if self.info.get("per_gpu") is None:
                    self._finish(run_source(group[0], report=report, **task))
                    continue
                for result in run_group(group, report=report, **task):
                    self._finish(result)
        except KeyboardInterrupt:
            self._stop()
            raise
        return self._close()

    def on_ray(self, ray, groups: list[list[SequenceSource]], task: dict) -> list[SequenceResult]:
        resources = task_resources(task["device"], self.info.get("tasks_per_gpu"))
        remote = ray.remote(max_retries=1, **resources)(_ray_task)
        progress = ray.remote(num_cpus=0)(_Progress).remote()
        grouped = self.info.get("per_gpu") is not None
        pending = {remote.remote(group, progress, grouped, **task): group for group in groups}
        starts: dict[str, int] = {}
        poll = progress.snapshot.remote()

        def read_progress(timeout: float) -> None:
            """Take the progress actor's latest snapshot if it is there within ``timeout``; never blocks longer."""
            nonlocal poll, starts
            if poll is None or not ray.wait([poll], timeout=timeout)[0]:
                return
            try:
                frames, starts = ray.get(poll)
                poll = progress.snapshot.remote()
            except ray.exceptions.RayError:  # the progress actor died: the bar moves with the results only
                poll = None
                return
            self.frames.update({k: v for k, v in frames.items() if k not in self.results})
            self._refresh()

        def collect(ref) -> list[SequenceResult]:
            group = pending.pop(ref)
            try:
                return ray.get(ref)
            except ray.exceptions.RayError as e:  # the worker died on both attempts, ran out of memory, ...
                read_progress(timeout=2.0)
                return [SequenceResult(s.name, str(s.path), str(self.out / s.name), "failed",
                                       f"{type(e).__name__}: {e}".splitlines()[0], attempts=starts.get(s.name, 0))
                        for s in group]

        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.25)
                read_progress(timeout=0)
                for ref in ready:
                    for result in collect(ref):
                        self._finish(result)
        except KeyboardInterrupt:
            finished, running = ray.wait(list(pending), num_returns=len(pending), timeout=0) if pending else ([], [])
            for ref in running:
                ray.cancel(ref)
            for ref in finished:  # ended before the interrupt: kept (on_result is not called any more)
                for result in collect(ref):
                    self._finish(result, notify=False)
            self._stop(starts)
            raise
        return self._close()

    def _refresh(self) -> None:
        total, done = sum(t for _, t in self.frames.values()), sum(d for d, _ in self.frames.values())
        if (total, done) != (self.bar.total, self.bar.n):
            self.bar.total, self.bar.n = total, done
            self.bar.refresh()

    def _finish(self, result: SequenceResult, notify: bool = True) -> None:
        self.results[result.name] = result
        if result.frames is not None:
            self.frames[result.name] = (result.frames, result.frames)
        self._refresh()
        self._write_table()
        if notify and self.on_result is not None:
            self.on_result(result)

    def _stop(self, starts: dict[str, int] | None = None) -> None:
        """Ctrl-C: what did not finish is ``"cancelled"``; the table and plot of what did are written."""
        for s in self.sources:
            if s.name not in self.results:
                self.results[s.name] = SequenceResult(s.name, str(s.path), str(self.out / s.name), "cancelled",
                                                      "interrupted (Ctrl-C)", attempts=(starts or {}).get(s.name, 0))
        self._close()

    def _close(self) -> list[SequenceResult]:
        self.bar.close()
        self._write_table()
        from .evaluation.comparison import plot_sequence_comparison

        rows = self._ordered()
        plot_sequence_comparison(self.out / "batch.png", [r.row() for r in rows])
        return rows

    def _ordered(self) -> list[SequenceResult]:
        return [self.results[s.name] for s in self.sources if s.name in self.results]

    def _write_table(self) -> None:
        rows = self._ordered()
        done = [r for r in rows if r.status == "ok"]
        wall = time.perf_counter() - self.start
        frames = sum(r.frames for r in done)
        table = {**self.info, "sequences": len(self.sources), "ok": len(done), "frames": frames, "wall_s": wall,
                 "fps": frames / wall, "rows": [{**r.row(), "traceback": r.traceback} for r in rows]}
        _replace(self.out / "batch.json", lambda f: json.dump(finite(table), f, indent=2, allow_nan=False))

        def write_csv(f):
            writer = csv.DictWriter(f, fieldnames=SequenceResult.columns())
            writer.writeheader()
            writer.writerows(r.row() for r in rows)

        _replace(self.out / "batch.csv", write_csv)


def _replace(path: Path, write: Callable) -> None:
    """Write ``path`` through a temporary file and a rename, so a reader never sees half a table."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        write(f)
    os.replace(tmp, path)
