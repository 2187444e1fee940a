"""Scan sequences: KITTI, folders of ``.bin``/``.npy``/``.ply``/``.pcd``, and a synthetic LiDAR generator.

Every reader has ``len``, indexing (``-> Frame``), iteration and ``poses`` (``[M, 4, 4]`` float64
``T_world_lidar`` or None). Names are imported on first use (the synthetic generator needs Warp).
"""

from __future__ import annotations

from pathlib import Path

from .._lazy import lazy_exports

_EXPORTS = {
    "Frame": "frame",
    "Sequence": "frame",
    "KittiSequence": "kitti",
    "FolderSequence": "folder",
    "SyntheticScene": "synthetic",
    "FastTurns": "synthetic",
    "simulate_scan": "synthetic",
    "generate_sequence": "synthetic",
}

__all__ = [*_EXPORTS, "open_sequence"]


def open_sequence(path: Path | str, sequence: str | int | None = None, columns: int = 4):
    """The reader for ``path``: :class:`KittiSequence` when a ``sequence`` is given or the folder has a KITTI
    marker (``sequences/``, ``velodyne/``, ``calib.txt``, ``times.txt``, ``timestamps/``), else
    :class:`FolderSequence`."""
    from .folder import FolderSequence
    from .kitti import KittiSequence

    path = Path(path)
    if path.is_file():
        raise ValueError(f"{path}: is a file; give a sequence folder (a KITTI sequence or a folder of scans)")
    if not path.is_dir():
        raise FileNotFoundError(f"no such sequence folder: {path}")
    kitti_markers = ("sequences", "velodyne", "calib.txt", "times.txt", "timestamps")
    if sequence is not None or any((path / m).exists() for m in kitti_markers):
        return KittiSequence(path, sequence, columns)
    return FolderSequence(path, columns=columns)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, ("open_sequence",))
