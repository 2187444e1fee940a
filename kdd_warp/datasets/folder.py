"""A folder of scans in any supported format, in natural sort order."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .frame import Frame, Sequence
from .io import natural_key, read_bin, read_kitti_poses, read_npy, read_open3d

SUFFIXES = (".bin", ".npy", ".ply", ".pcd")


class FolderSequence(Sequence):
    """Every scan file of a folder (``.bin``, ``.npy``, ``.ply``, ``.pcd``), sorted naturally.

    Args:
        root: the folder.
        pattern: glob selecting the files (default: all supported suffixes).
        columns: float32 values per point in ``.bin`` files (4 = KITTI x, y, z, reflectance; 3 = x, y, z).

    ``.ply``/``.pcd`` go through Open3D (imported on first use), ``.npy`` holds an ``[N, >=3]`` array.
    An optional ``poses.txt`` (KITTI format, already ``T_world_lidar``) with one pose per scan fills
    ``poses``; there are no per-point timestamps.
    """

    def __init__(self, root: Path | str, pattern: str | None = None, columns: int = 4):
        root = Path(root)
        if not root.is_dir():
            raise FileNotFoundError(f"scan folder not found: {root}")
        files = root.glob(pattern) if pattern else (p for p in root.iterdir() if p.suffix.lower() in SUFFIXES)
        self.root, self.columns = root, columns
        self.files = sorted((p for p in files if p.is_file()), key=natural_key)
        pose_file = root / "poses.txt"
        self.poses = read_kitti_poses(pose_file) if pose_file.is_file() else None
        if self.poses is not None and len(self.poses) != len(self.files):
            raise ValueError(f"{pose_file} has {len(self.poses)} poses but there are {len(self.files)} scans")

    def _read(self, i: int) -> Frame:
        path = self.files[i]
        suffix = path.suffix.lower()
        intensity = None
        if suffix == ".bin":
            points, intensity = read_bin(path, self.columns)
        elif suffix == ".npy":
            points = read_npy(path)
        elif suffix in (".ply", ".pcd"):
            points = read_open3d(path)
        else:
            raise ValueError(f"{path}: unsupported scan format {suffix!r} (supported: {', '.join(SUFFIXES)})")
        return Frame(np.ascontiguousarray(points, dtype=np.float32), None, self._pose(i), i, path, None, intensity)
