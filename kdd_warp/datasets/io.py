"""File formats: KITTI ``.bin`` scans, ``calib.txt``, pose files (KITTI and TUM), ``.npy``/``.ply``/``.pcd``.

Open3D (for ``.ply``/``.pcd``) is imported lazily, inside the functions that need it.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np


def natural_key(path: Path | str) -> list:
    """Sort key that orders embedded numbers numerically: ``2.bin`` before ``10.bin``."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", Path(path).name)]


def read_bin(path: Path | str, columns: int = 4) -> tuple[np.ndarray, np.ndarray | None]:
    """A raw float32 scan of ``columns`` values per point (KITTI: 4 = x, y, z, reflectance; 3 = x, y, z).

    Returns ``(points [N, 3] float32, intensity [N] float32 or None)``.
    """
    if isinstance(columns, bool) or not isinstance(columns, int) or columns < 3:
        raise ValueError(f"columns must be an int >= 3, got {columns!r}")
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % columns:
        raise ValueError(f"{path}: {raw.size} float32 values are not a multiple of columns={columns}")
    raw = raw.reshape(-1, columns)
    intensity = np.ascontiguousarray(raw[:, 3]) if columns >= 4 else None
    return np.ascontiguousarray(raw[:, :3]), intensity


def write_bin(path: Path | str, points: np.ndarray, intensity: np.ndarray | None = None) -> None:
    """Write a KITTI ``.bin`` scan (float32 x, y, z, reflectance; reflectance 0 when not given)."""
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    out = np.zeros((points.shape[0], 4), dtype=np.float32)
    out[:, :3] = points
    if intensity is not None:
        out[:, 3] = np.asarray(intensity, dtype=np.float32).reshape(-1)
    out.tofile(path)


def read_npy(path: Path | str) -> np.ndarray:
    """An ``[N, >=3]`` array saved with ``np.save``; the first three columns as float32."""
    arr = np.load(path)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise ValueError(f"{path}: expected an [N, >=3] array, got shape {arr.shape}")
    return np.ascontiguousarray(arr[:, :3], dtype=np.float32)


def read_open3d(path: Path | str) -> np.ndarray:
    """A ``.ply`` or ``.pcd`` point cloud through Open3D, as ``[N, 3]`` float32."""
    try:
        import open3d as o3d
    except ImportError as e:
        raise ImportError(f"reading {Path(path).suffix} files needs open3d (pip install open3d)") from e
    cloud = o3d.io.read_point_cloud(str(path))
    points = np.asarray(cloud.points, dtype=np.float32)
    if points.size == 0 and Path(path).stat().st_size > 0:
        raise ValueError(f"{path}: Open3D read no points")
    return points.reshape(-1, 3)


_PLY_TYPES = {"<f4": "float", "<f8": "double", "|u1": "uchar", "<i4": "int"}


def write_ply(path: Path | str, vertices: np.ndarray, comment: str | None = None) -> None:
    """Write vertices as a binary little-endian PLY, without Open3D: ``[N, 3]`` points (x, y, z float32), or a
    structured array whose fields (float32/float64/uint8/int32, little-endian) become the vertex properties."""
    if vertices.dtype.names is None:
        points = np.asarray(vertices, dtype="<f4").reshape(-1, 3)
        vertices = np.zeros(points.shape[0], dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
        vertices["x"], vertices["y"], vertices["z"] = points.T
    properties = "".join(f"property {_PLY_TYPES[vertices.dtype[n].str]} {n}\n" for n in vertices.dtype.names)
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        + (f"comment {comment}\n" if comment else "")
        + f"element vertex {vertices.shape[0]}\n{properties}end_header\n"
    )
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(vertices.tobytes())


def read_calib(path: Path | str) -> dict[str, np.ndarray]:
    """A KITTI ``calib.txt``: each ``KEY: v1 v2 ...`` line as a float64 array (``P*`` 3×4, ``Tr`` 4×4)."""
    calib = {}
    for line in Path(path).read_text().splitlines():
        if ":" not in line:
            continue
        key, values = line.split(":", 1)
        v = np.array([float(x) for x in values.split()], dtype=np.float64)
        if v.size == 12:
            v = np.vstack([v.reshape(3, 4), [0.0, 0.0, 0.0, 1.0]]) if key.strip() == "Tr" else v.reshape(3, 4)
        calib[key.strip()] = v
    return calib


def write_calib(path: Path | str, tr: np.ndarray) -> None:
    """Write a minimal KITTI ``calib.txt`` holding only the ``Tr`` line (velodyne → camera)."""
    Path(path).write_text("Tr: " + " ".join(f"{v:.12e}" for v in np.asarray(tr)[:3].reshape(-1)) + "\n")


def read_kitti_poses(path: Path | str) -> np.ndarray:
    """KITTI poses (12 numbers per line, a row-major 3×4) as ``[M, 4, 4]`` float64."""
    rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    if rows.size == 0:
        return np.zeros((0, 4, 4))
    if rows.shape[1] != 12:
        raise ValueError(f"{path}: KITTI poses have 12 numbers per line, got {rows.shape[1]}")
    poses = np.tile(np.eye(4), (rows.shape[0], 1, 1))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    return poses


def write_kitti_poses(path: Path | str, poses: np.ndarray) -> None:
    """Write ``[M, 4, 4]`` poses in KITTI format (the top 3×4, row-major, one pose per line)."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    np.savetxt(path, poses[:, :3, :].reshape(-1, 12), fmt="%.9e")


def read_tum_poses(path: Path | str) -> tuple[np.ndarray, np.ndarray]:
    """TUM poses (``timestamp tx ty tz qx qy qz qw`` per line, ``#`` comments) as ``(times [M], poses [M, 4, 4])``."""
    rows = np.loadtxt(path, dtype=np.float64, ndmin=2, comments="#")
    if rows.size == 0:
        return np.zeros(0), np.zeros((0, 4, 4))
    if rows.shape[1] != 8:
        raise ValueError(f"{path}: TUM poses have 8 numbers per line, got {rows.shape[1]}")
    poses = np.tile(np.eye(4), (rows.shape[0], 1, 1))
    poses[:, :3, :3] = quat_to_matrix(rows[:, 4:8])
    poses[:, :3, 3] = rows[:, 1:4]
    return rows[:, 0], poses


def write_tum_poses(path: Path | str, times: np.ndarray, poses: np.ndarray) -> None:
    """Write poses in TUM format: ``timestamp tx ty tz qx qy qz qw`` per line."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    if times.shape[0] != poses.shape[0]:
        raise ValueError(f"times has {times.shape[0]} entries but there are {poses.shape[0]} poses")
    rows = np.column_stack([times, poses[:, :3, 3], matrix_to_quat(poses[:, :3, :3])])
    np.savetxt(path, rows, fmt="%.9f", header="timestamp tx ty tz qx qy qz qw")


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternions ``[M, 4]`` (x, y, z, w; normalised here) → rotation matrices ``[M, 3, 3]``."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], axis=-1).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[M, 3, 3]`` → unit quaternions ``[M, 4]`` (x, y, z, w) with ``w >= 0``.

    Uses the largest of the four diagonal combinations per matrix, so it is stable for every angle.
    """
    r = np.asarray(r, dtype=np.float64).reshape(-1, 3, 3)
    trace = np.trace(r, axis1=1, axis2=2)
    cand = np.stack([trace, r[:, 0, 0], r[:, 1, 1], r[:, 2, 2]], axis=1)
    pick = np.argmax(cand, axis=1)
    q = np.empty((r.shape[0], 4))
    for k in range(4):
        m = pick == k
        if not m.any():
            continue
        a = r[m]
        if k == 0:
            s = 2.0 * np.sqrt(1.0 + trace[m])
            q[m] = np.stack([(a[:, 2, 1] - a[:, 1, 2]) / s, (a[:, 0, 2] - a[:, 2, 0]) / s,
                             (a[:, 1, 0] - a[:, 0, 1]) / s, s / 4], axis=1)
        else:
            i, j, l = (k - 1), k % 3, (k + 1) % 3
            s = 2.0 * np.sqrt(np.maximum(1.0 + a[:, i, i] - a[:, j, j] - a[:, l, l], 1e-300))
            v = np.empty((a.shape[0], 4))
            v[:, i] = s / 4
            v[:, j] = (a[:, j, i] + a[:, i, j]) / s
            v[:, l] = (a[:, l, i] + a[:, i, l]) / s
            v[:, 3] = (a[:, l, j] - a[:, j, l]) / s
            q[m] = v
    q *= np.where(q[:, 3:4] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)
