"""File formats: KITTI ``.bin`` scans, ``calib.txt``, pose files (KITTI and TUM), ``.npy``/``.ply``/``.pcd``.

Open3D (for ``.ply``/``.pcd``) is imported lazily, inside the functions that need it.
"""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path

import numpy as np


def natural_key(path: Path | str) -> list:
    """Sort key that orders embedded numbers numerically: ``2.bin`` before ``10.bin``."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", Path(path).name)]


MAX_POINTS = 100_000_000
"""The most points a scan file may declare (1.2 GB as float32 x, y, z): a header asking for more is refused before
anything is allocated."""


def read_bin(path: Path | str, columns: int = 4) -> tuple[np.ndarray, np.ndarray | None]:
    """A raw float32 scan of ``columns`` values per point (KITTI: 4 = x, y, z, reflectance; 3 = x, y, z).
    Returns ``(points [N, 3] float32, intensity [N] float32 or None)``.

    A size that is not a multiple of ``4 * columns`` bytes is a ``ValueError``, and so is a scan read with the wrong
    width when the file shows it: x, y, z, reflectance read as ``columns=3`` (or x, y, z as 4) gives points that
    jump across the scene from one to the next, while the other width gives a sweep in firing order.
    """
    if isinstance(columns, bool) or not isinstance(columns, int):
        raise TypeError(f"columns must be an int, got {type(columns).__name__}")
    if columns < 3:
        raise ValueError(f"columns must be an int >= 3, got {columns!r}")
    size = Path(path).stat().st_size
    if size % (4 * columns):
        hint = "".join(f"; columns={c} would fit" for c in (3, 4) if c != columns and size % (4 * c) == 0)
        raise ValueError(f"{path}: {size} bytes are not a multiple of {4 * columns} (float32 x {columns} values per "
                         f"point, columns={columns}){hint}")
    raw = np.fromfile(path, dtype=np.float32).reshape(-1, columns)
    other = 3 if columns == 4 else 4 if columns == 3 else None
    if other is not None and size % (4 * other) == 0 and _reads_better_as(raw, other):
        layout = "x, y, z, reflectance" if other == 4 else "x, y, z only"
        raise ValueError(f"{path} looks like {layout} scans (read with {other} columns the points follow the sweep, "
                         f"with {columns} they jump): pass columns={other} (--columns {other})")
    intensity = np.ascontiguousarray(raw[:, 3]) if columns >= 4 else None
    return np.ascontiguousarray(raw[:, :3]), intensity


def _reads_better_as(raw: np.ndarray, other: int, rows: int = 2048) -> bool:
    """Whether the first ``rows`` points of a scan are a coherent sweep with ``other`` columns and not as read:
    median step between consecutive points under 1/4 of the read one, and (for 4 columns) reflectance >= 0."""
    flat = raw.reshape(-1)[: rows * 12]
    read, alt = raw[: rows, :3], flat[: flat.size // other * other].reshape(-1, other)
    if read.shape[0] < 64 or not (np.isfinite(read).all() and np.isfinite(alt).all()):
        return False
    if other == 4 and alt[:, 3].min() < 0:
        return False

    def step(xyz):
        return float(np.median(np.linalg.norm(np.diff(xyz.astype(np.float64), axis=0), axis=1)))

    return step(alt[:, :3]) < 0.25 * step(read)


def write_bin(path: Path | str, points: np.ndarray, intensity: np.ndarray | None = None) -> None:
    """Write a KITTI ``.bin`` scan (float32 x, y, z, reflectance; reflectance 0 when not given)."""
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    out = np.zeros((points.shape[0], 4), dtype=np.float32)
    out[:, :3] = points
    if intensity is not None:
        out[:, 3] = np.asarray(intensity, dtype=np.float32).reshape(-1)
    out.tofile(path)


def read_npy(path: Path | str) -> np.ndarray:
    """An ``[N, >=3]`` numeric array saved with ``np.save``; the first three columns as float32. The header is checked
    before the data are read: shape, dtype, at most :data:`MAX_POINTS` rows, and the bytes it declares present."""
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
                np.lib.format.read_array_header_2_0
            shape, _, dtype = read_header(f)
            offset = f.tell()
    except (ValueError, EOFError, SyntaxError) as e:
        raise ValueError(f"{path}: not a .npy array file ({e})") from e
    if len(shape) != 2 or shape[1] < 3:
        raise ValueError(f"{path}: expected an [N, >=3] array, got shape {shape}")
    if dtype.kind not in "fiu":
        raise ValueError(f"{path}: expected a numeric array, got dtype {dtype}")
    _check_declared(path, shape[0], shape[0] * shape[1] * dtype.itemsize, Path(path).stat().st_size - offset)
    arr = np.load(path, allow_pickle=False)
    return np.ascontiguousarray(arr[:, :3], dtype=np.float32)


def _check_declared(path: Path | str, points: int, needed: int, available: int) -> None:
    """A file header that declares ``points`` points in ``needed`` bytes, when ``available`` follow it."""
    if points > MAX_POINTS:
        raise ValueError(f"{path}: the header declares {points} points, more than the limit of {MAX_POINTS}")
    if needed > available:
        raise ValueError(f"{path}: the header declares {points} points ({needed} bytes) but only {available} bytes "
                         "follow it (truncated or corrupt file)")


_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
              "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}


def _check_ply_header(path: Path, head: bytes) -> None:
    end = head.find(b"end_header")
    if end < 0:
        raise ValueError(f"{path}: no end_header in the first {len(head)} bytes: not a PLY file")
    data_start = head.index(b"\n", end) + 1 if b"\n" in head[end:] else len(head)
    lines = head[:end].decode("ascii", "replace").splitlines()
    binary = any(line.startswith("format binary") for line in lines)
    points, row, properties, fixed, in_vertex = 0, 0, 0, True, False
    for line in lines:
        words = line.split()
        if words[:1] == ["element"]:
            in_vertex = words[1:2] == ["vertex"]
            if in_vertex:
                points = _header_int(path, words[-1])
        elif words[:1] == ["property"] and in_vertex:
            fixed = fixed and words[1] != "list"
            row += _PLY_SIZES.get(words[1], 1)
            properties += 1
    needed = points * row if binary and fixed else points * 2 * max(properties, 1)  # ASCII: >= "v " a value
    _check_declared(path, points, needed, path.stat().st_size - data_start)


def _check_pcd_header(path: Path, head: bytes) -> None:
    fields: dict[str, list[str]] = {}
    data_start = 0
    for line in head.split(b"\n"):
        data_start += len(line) + 1
        words = line.decode("ascii", "replace").split()
        if words and not words[0].startswith("#"):
            fields[words[0].upper()] = words[1:]
        if words[:1] == ["DATA"]:
            break
    else:
        raise ValueError(f"{path}: no DATA line in the first {len(head)} bytes: not a PCD file")
    points = _header_int(path, (fields.get("POINTS") or ["0"])[0])
    sizes = [_header_int(path, v) for v in fields.get("SIZE", [])]
    counts = [_header_int(path, v) for v in fields.get("COUNT", ["1"] * len(sizes))]
    row = sum(s * c for s, c in zip(sizes, counts, strict=False))
    kind = fields["DATA"][0] if fields["DATA"] else "ascii"
    available = path.stat().st_size - data_start
    if kind == "binary_compressed":  # uint32 compressed size, uint32 uncompressed size, then LZF data
        available = 0
        with open(path, "rb") as f:
            f.seek(data_start)
            sizes_raw = f.read(8)
        if len(sizes_raw) == 8:
            available = int(np.frombuffer(sizes_raw, dtype="<u4")[1])
    needed = points * row if kind.startswith("binary") else points * 2 * max(len(sizes), 1)
    _check_declared(path, points, needed, available)


def _header_int(path: Path, word: str) -> int:
    try:
        return int(word)
    except ValueError as e:
        raise ValueError(f"{path}: header count {word!r} is not an integer") from e


def read_open3d(path: Path | str) -> np.ndarray:
    """A ``.ply`` or ``.pcd`` point cloud through Open3D, as ``[N, 3]`` float32. The header is read first: a point count
    over :data:`MAX_POINTS`, or more than the file's bytes can hold, is a ``ValueError`` before Open3D allocates."""
    try:
        import open3d as o3d
    except ImportError as e:
        raise ImportError(f"reading {Path(path).suffix} files needs open3d (pip install open3d)") from e
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(65536)
    (_check_ply_header if path.suffix.lower() == ".ply" else _check_pcd_header)(path, head)
    cloud = o3d.io.read_point_cloud(str(path))
    points = np.asarray(cloud.points, dtype=np.float32)
    if points.size == 0 and path.stat().st_size > 0:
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


def write_map_ply(path: Path | str, points: np.ndarray, surfel_points: np.ndarray, surfel_normals: np.ndarray) -> None:
    """Write a surfel map (e.g. :meth:`~kdd_warp.VoxelHashMap.points` and ``.surfels()``, ``[N, 3]`` and ``[S, 3]``
    each) as binary little-endian PLY: ``x y z nx ny nz`` float32 and ``surfel`` uchar per vertex, points first with
    a zero normal and ``surfel = 0``. ``path``: a str or ``os.PathLike`` (``TypeError`` otherwise: an int would be
    taken for a file descriptor)."""
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"path must be a str or os.PathLike, got {type(path).__name__}")
    n = points.shape[0]
    rows = np.zeros(n + surfel_points.shape[0], dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"),
                                                        ("ny", "<f4"), ("nz", "<f4"), ("surfel", "u1")])
    rows["x"], rows["y"], rows["z"] = np.concatenate([points, surfel_points]).T
    rows["nx"], rows["ny"], rows["nz"] = np.concatenate([np.zeros_like(points), surfel_normals]).T
    rows["surfel"][n:] = 1
    write_ply(path, rows, comment="kdd_warp VoxelHashMap")


def read_calib(path: Path | str) -> dict[str, np.ndarray]:
    """A KITTI ``calib.txt``: each ``KEY: v1 v2 ...`` line as a float64 array (``P*`` 3×4, ``Tr`` 4×4).
    A value that is not a number, NaN/inf, or a ``Tr`` that is not a rigid transform is a ``ValueError`` naming the
    file and line."""
    calib = {}
    for number, line in enumerate(check_text_file(path, "calibration file").read_text().splitlines(), 1):
        if ":" not in line:
            continue
        key, values = (part.strip() for part in line.split(":", 1))
        v = np.array(parse_line(path, number, values), dtype=np.float64)
        if v.size == 12:
            v = np.vstack([v.reshape(3, 4), [0.0, 0.0, 0.0, 1.0]]) if key == "Tr" else v.reshape(3, 4)
        if key == "Tr":
            if v.shape != (4, 4):
                raise ValueError(f"{path}:{number}: Tr has 12 numbers (a row-major 3x4), got {v.size}")
            error = np.abs(v[:3, :3] @ v[:3, :3].T - np.eye(3)).max()
            if error > 1e-2 or np.linalg.det(v[:3, :3]) < 0:
                raise ValueError(f"{path}:{number}: Tr is not a rigid transform (its rotation is off a proper "
                                 f"rotation by {error:.3g})")
        calib[key] = v
    return calib


def parse_line(path: Path | str, number: int, text: str, width: int | None = None) -> list[float]:
    """The finite floats of line ``number`` of a text file (``width`` of them when given), or a ``ValueError``
    naming ``path:number``."""
    try:
        values = [float(x) for x in text.split()]
    except ValueError as e:
        raise ValueError(f"{path}:{number}: not a number ({e})") from e
    if not np.isfinite(values).all():
        raise ValueError(f"{path}:{number}: NaN or inf")
    if width is not None and len(values) != width:
        raise ValueError(f"{path}:{number}: expected {width} numbers per line, got {len(values)}")
    return values


def check_text_file(path: Path | str, what: str) -> Path:
    """``path`` if it is a text file; a ``ValueError`` naming it when it is a folder or holds binary data (a NUL
    byte or invalid UTF-8 in its first 64 KiB), ``FileNotFoundError`` when it does not exist."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path}: is a folder, not a {what}")
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    try:
        head.decode("utf-8")
    except UnicodeDecodeError as e:
        if e.start < len(head) - 3:  # not just a character cut at the 64 KiB boundary
            raise ValueError(f"{path}: binary data, not a text {what}") from None
    if b"\0" in head:
        raise ValueError(f"{path}: binary data, not a text {what}")
    return path


def _rows(path: Path | str, width: int, layout: str) -> np.ndarray:
    """The rows of a pose file (``#`` comments and blank lines skipped), each of ``width`` finite numbers: by
    ``np.loadtxt`` when the file is good, else line by line to name the first bad line."""
    check_text_file(path, f"{layout} pose file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # loadtxt's "input contained no data": the line scan handles it
            fast = np.loadtxt(path, dtype=np.float64, ndmin=2, comments="#")
        if fast.shape[1:] == (width,) and np.isfinite(fast).all():
            return fast
    except ValueError:
        pass
    rows = []
    for number, line in enumerate(Path(path).read_text().splitlines(), 1):
        text = line.split("#", 1)[0]
        if not text.strip():
            continue
        values = parse_line(path, number, text)
        if len(values) != width:
            raise ValueError(f"{path}:{number}: {layout} poses have {width} numbers per line, got {len(values)}")
        rows.append(values)
    return np.array(rows, dtype=np.float64).reshape(-1, width)


def write_calib(path: Path | str, tr: np.ndarray) -> None:
    """Write a minimal KITTI ``calib.txt`` holding only the ``Tr`` line (velodyne → camera)."""
    Path(path).write_text("Tr: " + " ".join(f"{v:.12e}" for v in np.asarray(tr)[:3].reshape(-1)) + "\n")


def read_kitti_poses(path: Path | str) -> np.ndarray:
    """KITTI poses (12 numbers per line, a row-major 3×4) as ``[M, 4, 4]`` float64; a bad line (count, not a number,
    NaN/inf) is a ``ValueError`` naming ``file:line``."""
    rows = _rows(path, 12, "KITTI")
    poses = np.tile(np.eye(4), (rows.shape[0], 1, 1))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    return poses


def write_kitti_poses(path: Path | str, poses: np.ndarray) -> None:
    """Write ``[M, 4, 4]`` poses in KITTI format (the top 3×4, row-major, one pose per line)."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    np.savetxt(path, poses[:, :3, :].reshape(-1, 12), fmt="%.9e")


def read_tum_poses(path: Path | str) -> tuple[np.ndarray, np.ndarray]:
    """TUM poses (``timestamp tx ty tz qx qy qz qw`` per line, ``#`` comments) as ``(times [M], poses [M, 4, 4])``;
    a bad line (count, not a number, NaN/inf, a zero quaternion) is a ``ValueError`` naming ``file:line``."""
    rows = _rows(path, 8, "TUM")
    zero = np.linalg.norm(rows[:, 4:8], axis=1) < 1e-12
    if zero.any():
        number = _data_line_numbers(path)[int(np.argmax(zero))]
        raise ValueError(f"{path}:{number}: the quaternion is zero: no rotation")
    poses = np.tile(np.eye(4), (rows.shape[0], 1, 1))
    poses[:, :3, :3] = quat_to_matrix(rows[:, 4:8])
    poses[:, :3, 3] = rows[:, 1:4]
    return rows[:, 0], poses


def _data_line_numbers(path: Path | str) -> list[int]:
    lines = Path(path).read_text().splitlines()
    return [n for n, line in enumerate(lines, 1) if line.split("#", 1)[0].strip()]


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
