"""KITTI odometry sequences: the official layout and flat KITTI-format folders."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .frame import Frame, Sequence
from .io import natural_key, parse_line, read_bin, read_calib, read_kitti_poses


def lidar_poses(camera_poses: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """KITTI camera-0 poses → LiDAR poses: ``T_lidar = inv(Tr) · T_cam · Tr`` (``Tr``: velodyne → camera)."""
    return np.linalg.inv(tr) @ camera_poses @ tr


class KittiSequence(Sequence):
    """A KITTI odometry sequence, read lazily frame by frame.

    Layouts:
        * official: ``root/sequences/XX/{velodyne/*.bin, calib.txt, times.txt}`` with ground truth in
          ``root/poses/XX.txt`` (pass ``sequence="XX"`` or an int); ``root`` may also be the
          ``sequences/XX`` folder itself.
        * flat: ``root/velodyne/*.bin`` or ``root/*.bin``, with optional ``poses.txt``, ``calib.txt``,
          ``times.txt`` and per-point timestamps ``timestamps/NNNNNN.npy`` (as written by
          :func:`kdd_warp.datasets.synthetic.generate_sequence`).

    Poses are KITTI camera-0 poses converted into the LiDAR frame with ``calib.txt``'s ``Tr``
    (identity when there is no calib file); ``poses`` is ``[M, 4, 4]`` float64 ``T_world_lidar`` or None.
    Scans are float32 x, y, z, reflectance (``columns=4``) unless ``columns`` says otherwise.
    """

    def __init__(self, root: Path | str, sequence: str | int | None = None, columns: int = 4):
        root = Path(root)
        if sequence is not None:
            name = f"{int(sequence):02d}" if isinstance(sequence, int) else str(sequence)
            if not name or name in (".", "..") or "/" in name or "\\" in name:
                raise ValueError(f"sequence must name a folder of {root / 'sequences'} (e.g. '00'), got {name!r}")
            seq_dir, pose_file = root / "sequences" / name, root / "poses" / f"{name}.txt"
        elif (root / "sequences").is_dir():
            raise ValueError(f"{root} holds the official KITTI layout: pass sequence=, e.g. sequence='00'")
        elif root.parent.name == "sequences":
            seq_dir, pose_file = root, root.parent.parent / "poses" / f"{root.name}.txt"
        else:
            seq_dir, pose_file = root, root / "poses.txt"
        if not seq_dir.is_dir():
            raise FileNotFoundError(f"KITTI sequence folder not found: {seq_dir}")
        scan_dir = seq_dir / "velodyne" if (seq_dir / "velodyne").is_dir() else seq_dir
        self.root, self.columns = seq_dir, columns
        self.files = sorted(scan_dir.glob("*.bin"), key=natural_key)
        calib_file = seq_dir / "calib.txt"
        self.tr = read_calib(calib_file).get("Tr", np.eye(4)) if calib_file.is_file() else np.eye(4)
        self.poses = self._load_poses(pose_file)
        self.times = self._load_times(seq_dir / "times.txt")
        self.timestamp_dir = seq_dir / "timestamps"

    def _load_poses(self, path: Path) -> np.ndarray | None:
        if not path.is_file():
            return None
        poses = read_kitti_poses(path)
        if len(poses) != len(self.files):
            raise ValueError(f"{path} has {len(poses)} poses but there are {len(self.files)} scans")
        return lidar_poses(poses, self.tr)

    def _load_times(self, path: Path) -> np.ndarray | None:
        if not path.is_file():
            return None
        times = np.array([parse_line(path, n, line, width=1)[0]
                          for n, line in enumerate(path.read_text().splitlines(), 1) if line.strip()], dtype=np.float64)
        if len(times) != len(self.files):
            raise ValueError(f"{path} has {len(times)} times but there are {len(self.files)} scans")
        return times

    def _read(self, i: int) -> Frame:
        path = self.files[i]
        points, intensity = read_bin(path, self.columns)
        stamp_file = self.timestamp_dir / f"{path.stem}.npy"
        timestamps = None
        if stamp_file.is_file():
            timestamps = np.load(stamp_file).astype(np.float64).reshape(-1)
            if timestamps.shape[0] != points.shape[0]:
                raise ValueError(f"{stamp_file} has {timestamps.shape[0]} timestamps for {points.shape[0]} points")
        return Frame(points, timestamps, self._pose(i), i, path, self._time(i), intensity)
