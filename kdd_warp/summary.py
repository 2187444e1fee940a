"""What a run leaves, shared by the runner, batches and the CLI: the :class:`RunSummary` of ``summary.json``, strict
JSON, and the map file check."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

MAP_SUFFIXES = (".ply",)
FPS_NOTE = ("frames/s over the frames that loaded no Warp kernels (warmup_frames loaded them: compiled on a first run, "
            "read from the kernel cache after)")


@dataclass
class FrontEndSummary:
    """What the front-ends did in a run (``KDDOdometry.front_end_summary``): the resolved ``mode`` and
    ``schedule``, per front-end the sweeps it ran on, the front-end guesses taken, the sweeps in doubt, and the
    unexplained and lost frames."""

    mode: str
    schedule: str
    runs: dict[str, int]
    guesses_taken: int
    doubts: int
    unexplained: list[int]
    lost: list[int]


@dataclass
class RunSummary:
    """One run's figures (``summary.json``): ``complete`` (False: it stopped, ``stopped`` says why), ``frames``
    done and ``tracked_frames`` (not lost), ``wall_s``, ``first_frame_s``, ``fps`` over the frames that loaded no
    Warp kernels (None when every frame did), the ``warmup_frames`` that did, their ``warmup_s`` and whether any
    ``compiled_kernels``, ``device``, the final ``map_memory_bytes``, ``lost_frames`` (constant-velocity poses),
    ``bad_frames`` (unreadable: frame, file, error), the ``front_end`` summary, and with ground truth the trajectory
    ``metrics`` (None with a ``metrics_reason`` when they cannot be computed)."""

    complete: bool
    frames: int
    tracked_frames: int
    wall_s: float
    first_frame_s: float
    fps: float | None
    warmup_frames: list[int]
    warmup_s: float
    compiled_kernels: bool
    device: str
    map_memory_bytes: int
    lost_frames: list[int]
    bad_frames: list[dict]
    front_end: FrontEndSummary | None = None
    fps_note: str = FPS_NOTE
    stopped: str | None = None
    metrics: dict | None = None
    metrics_reason: str | None = None
    has_ground_truth: bool = field(default=False, repr=False)

    def to_dict(self) -> dict:
        """The ``summary.json`` mapping: ``stopped`` only when the run stopped, ``metrics`` only with ground truth
        (``metrics_reason`` only when they could not be computed)."""
        values = dataclasses.asdict(self)
        del values["has_ground_truth"]
        if self.stopped is None:
            del values["stopped"]
        if not self.has_ground_truth:
            del values["metrics"]
        if self.metrics_reason is None:
            del values["metrics_reason"]
        return values


def write_json(path: Path | str, value) -> None:
    """``value`` as strict JSON (no ``NaN``/``Infinity``: a non-finite float becomes null)."""
    Path(path).write_text(json.dumps(finite(value), indent=2, allow_nan=False))


def finite(value):
    """``value`` (nested dicts/lists of numbers) with every non-finite float as None and numpy scalars as Python's."""
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def check_map_path(path: Path | str) -> Path:
    """The ``save_map`` destination, checked before a run: a ``.ply`` file name in an existing folder, not a folder,
    not an existing file (it is never overwritten)."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"--save-map {path}: is a folder; give a file name such as {path / 'map.ply'}")
    if path.suffix.lower() not in MAP_SUFFIXES:
        raise ValueError(f"--save-map {path}: the map is written as PLY; use a {'/'.join(MAP_SUFFIXES)} file name")
    if not path.parent.is_dir():
        raise ValueError(f"--save-map {path}: the folder {path.parent} does not exist")
    if path.exists():
        raise ValueError(f"--save-map {path}: exists already; remove it or choose another name")
    return path
