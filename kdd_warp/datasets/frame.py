"""The frame record every sequence reader yields, and the reader interface."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class Frame:
    """One LiDAR scan.

    Attributes:
        points: ``[N, 3]`` float32 coordinates in the sensor frame (metres).
        timestamps: ``[N]`` float64 per-point times normalised to ``[0, 1]`` over the sweep (1 = end of
            the sweep, the time of ``pose``), or None when the source has none.
        pose: 4×4 float64 ground-truth ``T_world_lidar``, or None.
        index: position of the frame in its sequence.
        path: the file it was read from (None for in-memory scans).
        time: acquisition time in seconds (e.g. KITTI ``times.txt``), or None.
        intensity: ``[N]`` float32 reflectance, or None.
        material: ``[N]`` int64 per-point class labels where the source knows them (synthetic scans: the
            :data:`~kdd_warp.datasets.synthetic.MATERIALS` index of the surface hit), or None.
    """

    points: np.ndarray
    timestamps: np.ndarray | None = None
    pose: np.ndarray | None = None
    index: int = 0
    path: Path | None = None
    time: float | None = None
    intensity: np.ndarray | None = None
    material: np.ndarray | None = None


class Sequence:
    """Base of the readers: a list of scan files read lazily. Subclasses implement ``_read(i)``."""

    files: list[Path]
    poses: np.ndarray | None = None
    times: np.ndarray | None = None

    def _read(self, i: int) -> Frame:
        raise NotImplementedError

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int) -> Frame:
        if not isinstance(i, (int, np.integer)):
            raise TypeError(f"frame index must be an int, got {type(i).__name__}")
        n = len(self.files)
        if not -n <= i < n:
            raise IndexError(f"frame index {i} out of range for a sequence of {n} frames")
        return self._read(int(i) % n)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self._read(i)

    def _pose(self, i: int) -> np.ndarray | None:
        return None if self.poses is None else self.poses[i].copy()

    def _time(self, i: int) -> float | None:
        return None if self.times is None else float(self.times[i])
