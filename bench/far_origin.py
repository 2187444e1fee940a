"""Far-origin figures of issue 15: the same problems at the origin and shifted by an offset.

Run against any checkout (the same public API before and after the fix):
``python bench/far_origin.py`` (the car pair of ../shared/data is used when present).
Prints one ``name | offset | value`` row per figure (markdown table rows).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

import kdd_warp
from kdd_warp.structures.voxel_map import VoxelHashMap

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "libpointmatcher_car_pair"
OFFSETS = (0.0, 3e2, 1e3, 1e5, 5e6)
ROWS: list[tuple[str, str, str]] = []


def row(name: str, offset: float, value) -> None:
    ROWS.append((name, f"{offset:g}", str(value)))
    print(f"| {name} | {offset:g} | {value} |", flush=True)


def icp_shift() -> None:
    """The issue's 4 m cloud moved by 2 cm: translation error of the estimate and the degenerate flag."""
    g = torch.Generator().manual_seed(0)
    tgt = torch.rand(5000, 3, dtype=torch.float64, generator=g) * 4
    src = tgt - torch.tensor([0.02, 0.0, 0.0], dtype=torch.float64)
    for off in OFFSETS:
        o = torch.tensor([off, -off, 0.5 * off], dtype=torch.float64)
        r = kdd_warp.icp(src + o, tgt + o, max_correspondence_distance=0.3)
        err = abs(r.transformation[0, 3] - 0.02) + abs(r.transformation[1, 3]) + abs(r.transformation[2, 3])
        row("icp 4 m cloud, 2 cm shift: ‖t − t_true‖₁ (m), degenerate", off, f"{err:.2e}, {r.info['degenerate']}")


def search_and_subsample() -> None:
    """Radius/kNN rows and voxels that differ from a float64 computation, barycentre displacement."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(1)
    cloud = rng.uniform(0, 20, (20000, 3))
    queries = cloud[:5000] + rng.normal(0, 0.05, (5000, 3))
    tree = cKDTree(cloud)
    ref_radius = [sorted(r) for r in tree.query_ball_point(queries, 0.5)]
    _, ref_knn = tree.query(queries[:4000], 8)
    v = 0.1
    keys = np.floor(cloud / v).astype(np.int64)
    for off in OFFSETS:
        o = np.array([off, -off, 0.5 * off])
        q, s = torch.from_numpy(queries + o), torch.from_numpy(cloud + o)
        idx, counts = kdd_warp.radius_neighbors(q, s, 0.5, 64, return_counts=True)
        rows = idx.numpy()
        bad_r = sum(sorted(r[r < len(cloud)].tolist()) != ref for r, ref in zip(rows, ref_radius, strict=True))
        kidx, _ = kdd_warp.knn(q[:4000], s, 8)
        bad_k = int((np.sort(kidx.numpy(), 1) != np.sort(ref_knn, 1)).any(1).sum())
        sub, _, inverse = kdd_warp.grid_subsample(s, v)
        inv = inverse.numpy()
        # points whose voxel (first-point representative) differs from the float64 voxel of that point
        first_key = keys[np.unique(inv, return_index=True)[1]]
        bad_v = int((first_key[inv] != keys).any(1).sum())
        ref_bary = np.zeros((sub.shape[0], 3))
        np.add.at(ref_bary, inv, cloud)
        ref_bary /= np.bincount(inv, minlength=sub.shape[0])[:, None]
        move = float(np.abs(sub.numpy() - o - ref_bary).max())
        row("radius rows ≠ float64 (of 5000)", off, bad_r)
        row("kNN rows ≠ float64 (of 4000)", off, bad_k)
        row("points in another voxel than float64 (of 20000)", off, bad_v)
        row("barycentre max error (m)", off, f"{move:.1e}")


def knn_outside_box() -> None:
    idx, d = kdd_warp.knn(torch.tensor([[1.0, 0, 0], [0.0, 5, 0]]), torch.tensor([[0.0, 0, 0], [0.1, 0, 0]]), 2)
    row("knn query outside the support box: row 1", 0.0, f"{idx[1].tolist()}, {[round(x, 3) for x in d[1].tolist()]}")


def voxel_key_alias() -> None:
    m = VoxelHashMap(voxel_size=0.05)
    m.insert(torch.zeros(1, 3, dtype=torch.float64))
    far = torch.tensor([[2**21 * 0.05, 0.0, 0.0]], dtype=torch.float64)
    try:
        d = float(m.nearest(far).distance[0])
        row("voxel map v=0.05: nearest of a query 104.9 km away (m)", 0.0, f"{d:.4g}")
    except ValueError as err:
        row("voxel map v=0.05: nearest of a query 104.9 km away (m)", 0.0, f"ValueError: {err}")


def max_iterations_wrap() -> None:
    g = torch.Generator().manual_seed(0)
    tgt = torch.rand(2000, 3, dtype=torch.float64, generator=g) * 4
    src = tgt - torch.tensor([0.2, 0.0, 0.0], dtype=torch.float64)
    try:
        r = kdd_warp.icp(src, tgt, max_correspondence_distance=0.5, max_iterations=2**31)
        row("icp max_iterations=2³¹: iterations run", 0.0, r.info["iterations"])
    except (ValueError, OverflowError) as err:
        row("icp max_iterations=2³¹: iterations run", 0.0, f"{type(err).__name__}: {err}")


def huge_coordinates() -> None:
    code = ("import torch, kdd_warp; t = torch.rand(100, 3, dtype=torch.float64) * 4\n"
            "try:\n kdd_warp.icp(t + 1e39, t + 1e39); print('returned')\n"
            "except ValueError as e: print('ValueError:', e)")
    try:
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=20).stdout.strip()
    except subprocess.TimeoutExpired:
        out = "hangs (killed after 20 s)"
    row("icp on float64 clouds near 1e39", 1e39, out)


def register_car() -> None:
    if not DATA.is_dir():
        return
    target = np.loadtxt(DATA / "car_cloud400.csv", delimiter=",", skiprows=1)[:, :3]
    source = np.loadtxt(DATA / "car_cloud401.csv")[:, :3]
    base = kdd_warp.register(torch.from_numpy(source), torch.from_numpy(target), descriptor="fpfh")
    for off in (1e3, 1e5, 5e6):
        o = np.array([off, -off, 0.5 * off])
        r = kdd_warp.register(torch.from_numpy(source + o), torch.from_numpy(target + o), descriptor="fpfh")
        # the shifted estimate brought back to the unshifted frame, against the unshifted estimate
        S = np.eye(4)
        S[:3, 3] = o
        E = np.linalg.inv(base.transformation) @ np.linalg.inv(S) @ r.transformation @ S
        dt, dr = np.linalg.norm(E[:3, 3]), np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1)))
        stages = [s.get("degenerate") for s in r.info.get("icp", [])]
        row("register() car pair vs unshifted: Δt (m), Δθ (°), ICP stages degenerate", off,
            f"{dt:.1e}, {dr:.1e}, {stages}")


if __name__ == "__main__":
    torch.set_num_threads(1)
    print("| figure | offset (m) | value |\n|---|---|---|")
    for f in (icp_shift, search_and_subsample, knn_outside_box, voxel_key_alias, max_iterations_wrap,
              huge_coordinates, register_car):
        f()
