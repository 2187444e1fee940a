"""The real scan pairs of ``../shared/data`` that the registration tests use, and their pack for the GPU machine.

``load(name)`` gives ``(source, target, T_target_source)`` float64 arrays from the data folder where every file of
the pair is there; otherwise from the pack ``.device/real_pairs.npz`` where it holds the pair; otherwise the test
is skipped, naming the missing file. The pack (``python tests/real_pairs.py pack``, made here before a GPU call,
which carries ``.device`` but not ``../shared``) keeps each cloud's first point per voxel of a third of the
voxel that ``register()`` picks for it, coordinates quantised to 16 bits over the cloud's box (< 3 mm on these
clouds): what registration sees, in under 1 MB.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from packing import quantise, unquantise

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
PACK = Path(__file__).resolve().parents[1] / ".device" / "real_pairs.npz"
Pair = tuple[np.ndarray, np.ndarray, np.ndarray]


def _cloud(path: Path) -> np.ndarray:
    o3d = pytest.importorskip("open3d")
    return np.asarray(o3d.io.read_point_cloud(str(path)).points)


def _small_gicp(d: Path) -> Pair:
    return _cloud(d / "source.ply"), _cloud(d / "target.ply"), np.loadtxt(d / "T_target_source.txt")


def _car(d: Path) -> Pair:
    target = np.loadtxt(d / "car_cloud400.csv", delimiter=",", skiprows=1)[:, :3]
    source = np.loadtxt(d / "car_cloud401.csv")[:, :3]
    row = next(line for line in (d / "carCloudList.csv").read_text().splitlines() if line.startswith("car_cloud401"))
    return source, target, np.array([float(v) for v in row.split(",")[1:]]).reshape(4, 4)


def _kitti(d: Path) -> Pair:
    target = np.fromfile(d / "000000_xyzi.bin", dtype=np.float32).reshape(-1, 4)[:, :3]
    source = np.fromfile(d / "000001_xyz.bin", dtype=np.float32).reshape(-1, 3)
    return source.astype(np.float64), target.astype(np.float64), np.loadtxt(d / "T_0_1_velodyne_gicp_reference.txt")


def _match3d(d: Path) -> Pair:
    return np.load(d / "src.npy"), np.load(d / "ref.npy"), np.load(d / "gt.npy")


def _room(d: Path) -> Pair:
    scan1, scan2 = _cloud(d / "room_scan1.pcd"), _cloud(d / "room_scan2.pcd")
    return scan2, scan1, np.loadtxt(d / "T_scan1_scan2_gicp_reference.txt")


# name: (reader, the files it reads)
READERS: dict[str, tuple[Callable[[Path], Pair], tuple[str, ...]]] = {
    "small_gicp_pair": (_small_gicp, ("source.ply", "target.ply", "T_target_source.txt")),
    "libpointmatcher_car_pair": (_car, ("car_cloud400.csv", "car_cloud401.csv", "carCloudList.csv")),
    "kitti00_pair": (_kitti, ("000000_xyzi.bin", "000001_xyz.bin", "T_0_1_velodyne_gicp_reference.txt")),
    "pcl_room_scans": (_room, ("room_scan1.pcd", "room_scan2.pcd", "T_scan1_scan2_gicp_reference.txt")),
    "match3d_pair": (_match3d, ("src.npy", "ref.npy", "gt.npy")),
}


def missing(name: str) -> Path | None:
    """The first file of pair ``name`` absent from the data folder, or None."""
    return next((DATA / name / f for f in READERS[name][1] if not (DATA / name / f).is_file()), None)


def load(name: str) -> Pair:
    """``(source, target, T_target_source)`` of pair ``name``: from the data folder, else the pack, else a skip."""
    absent = missing(name)
    if absent is None:
        return READERS[name][0](DATA / name)
    if PACK.is_file():
        with np.load(PACK) as pack:
            if f"{name}/reference" in pack.files:
                return tuple(unquantise(pack, f"{name}/{c}") for c in ("source", "target")) + (
                    pack[f"{name}/reference"],)
    pytest.skip(f"real data not found: {absent} (and no pack of it at {PACK})")


def pack(path: Path = PACK) -> None:
    """Write the pack of every pair whose files are all in the data folder."""
    import torch

    from kdd_warp import grid_subsample
    from kdd_warp.registration import auto_voxel_size

    arrays: dict[str, np.ndarray] = {}
    for name in READERS:
        if missing(name) is not None:
            print(f"{name}: not packed ({missing(name)} is missing)")
            continue
        source, target, reference = READERS[name][0](DATA / name)
        arrays[f"{name}/reference"] = reference
        for key, cloud in (("source", source), ("target", target)):
            t = torch.from_numpy(np.ascontiguousarray(cloud))
            _, _, inverse = grid_subsample(t, auto_voxel_size(t) / 3, mode="first")
            first = np.unique(inverse.numpy(), return_index=True)[1]
            arrays.update(quantise(cloud[np.sort(first)], f"{name}/{key}"))
            print(f"{name}/{key}: {len(cloud)} -> {len(first)} points")
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)
    print(f"wrote {path} ({path.stat().st_size / 1024:.0f} KiB)")


if __name__ == "__main__":
    if sys.argv[1:] != ["pack"]:
        sys.exit("usage: python tests/real_pairs.py pack")
    pack()
