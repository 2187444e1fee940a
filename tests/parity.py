"""CPU/CUDA parity: small deterministic cases whose CPU outputs are stored as a fixture.

The GPU machine has no Warp CPU back-end, so a CUDA run is compared with outputs saved here on the CPU:
``python tests/parity.py`` rewrites ``tests/fixtures/parity.npz``; ``tests/test_parity.py`` re-runs every
case on each device under test and compares.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from clouds import lidar_scan, uniform
from packing import quantise, unquantise

import kdd_warp

FIXTURE = Path(__file__).parent / "fixtures" / "parity.npz"


def _scan() -> np.ndarray:
    return lidar_scan(seed=3, beams=16, columns=300)


def _t(a: np.ndarray, device: str) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a)).to(device)


def radius_case(device: str) -> dict[str, np.ndarray]:
    p = _t(_scan(), device)
    return {"idx": kdd_warp.radius_neighbors(p, p, 0.6, 16).cpu().numpy()}


def knn_case(device: str) -> dict[str, np.ndarray]:
    p = _t(_scan(), device)
    idx, dist = kdd_warp.knn(p[::4], p, 8)
    return {"idx": idx.cpu().numpy(), "dist": dist.cpu().numpy()}


def subsample_case(device: str) -> dict[str, np.ndarray]:
    p = _t(_scan(), device)
    out = {}
    for mode in ("first", "barycenter", "center_nearest"):
        sub, lengths, inverse = kdd_warp.grid_subsample(p, 0.4, mode=mode)
        out[f"{mode}_points"], out[f"{mode}_inverse"] = sub.cpu().numpy(), inverse.cpu().numpy()
    return out


def kpconv_case(device: str) -> dict[str, np.ndarray]:
    g = torch.Generator().manual_seed(0)
    pts = _t(uniform(400, 5, extent=3.0), device)
    nb = kdd_warp.radius_neighbors(pts, pts, 0.6, 20)
    feats = torch.randn(400, 8, generator=g).to(device).requires_grad_()
    kp = (torch.randn(15, 3, generator=g) * 0.3).to(device)
    w = (torch.randn(15, 8, 4, generator=g) * 0.1).to(device).requires_grad_()
    out = kdd_warp.kpconv(pts, pts, nb, feats, kp, w, 0.4, normalize="valid")
    out.square().sum().backward()
    return {"out": out.detach().cpu().numpy(), "dfeat": feats.grad.cpu().numpy(), "dw": w.grad.cpu().numpy()}


def normals_fpfh_case(device: str) -> dict[str, np.ndarray]:
    p = _t(_scan()[::3].copy(), device)
    normals = kdd_warp.estimate_normals(p, k=16)
    feat = kdd_warp.fpfh(p, normals.normals, 1.5, 50)
    return {"normals": normals.normals.cpu().numpy(), "curvature": normals.curvature.cpu().numpy(),
            "fpfh": feat.cpu().numpy()}


def matching_case(device: str) -> dict[str, np.ndarray]:
    g = torch.Generator().manual_seed(1)
    a, b = torch.randn(700, 32, generator=g), torch.randn(900, 32, generator=g)
    return {"pairs": kdd_warp.match_descriptors(a.to(device), b.to(device)).cpu().numpy()}


def _pair(device: str):
    rng = np.random.default_rng(2)
    src = uniform(600, 7, extent=8.0).astype(np.float64)
    angle = 0.3
    R = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    tgt = src @ R.T + np.array([0.5, -0.2, 0.1]) + rng.normal(0, 0.01, src.shape)
    return _t(src.astype(np.float32), device), _t(tgt.astype(np.float32), device)


def ransac_case(device: str) -> dict[str, np.ndarray]:
    src, tgt = _pair(device)
    corr = torch.stack([torch.arange(600), torch.arange(600)], 1)
    corr[::2, 1] = torch.randperm(600, generator=torch.Generator().manual_seed(3))[:300]  # 50 % outliers
    res = kdd_warp.ransac_register(src, tgt, corr.to(device), n_hypotheses=2000, inlier_threshold=0.05)
    return {"transformation": res.transformation, "n_inliers": np.array(len(res.inliers))}


def icp_case(device: str) -> dict[str, np.ndarray]:
    src, tgt = _pair(device)
    normals = torch.nn.functional.normalize(tgt.double().sin(), dim=1).float()
    normals[::3] = 0  # mixed point-to-point / point-to-plane rows
    T = np.eye(4)
    T[:3, 3] = [0.4, -0.1, 0.05]
    H, g, chi2 = kdd_warp.icp_normal_equations(src, tgt, T, 0.5, normals)
    return {"H": H.cpu().numpy(), "g": g.cpu().numpy(), "chi2": np.array(float(chi2))}


def icp_run_case(device: str) -> dict[str, np.ndarray]:
    src, tgt = _pair(device)
    res = kdd_warp.icp(src, tgt, None, 1.0, 0.3, 30, 1e-10)
    return {"transformation": res.transformation, "iterations": np.array(res.info["iterations"])}


ODOMETRY_FRAMES, ODOMETRY_AZIMUTH = 6, 400
ULP_DRAWS = 5  # perturbed runs that measure the odometry case's sensitivity


def simulate_odometry_scans() -> list[dict[str, np.ndarray]]:
    """The odometry case's sweeps, ray-cast on the CPU and packed for the fixture (read back by
    :func:`odometry_scans`)."""
    from kdd_warp.datasets.synthetic import SyntheticScene, simulate_scan

    scene = SyntheticScene(seed=4, n_frames=ODOMETRY_FRAMES, speed=8.0)
    world = scene.trajectory.poses(scene.frame_time(np.arange(ODOMETRY_FRAMES)))
    return [quantise(simulate_scan(scene, world[i], None, ODOMETRY_AZIMUTH, 0.0, seed=i, device="cpu").points,
                     f"inputs/odometry_scan{i}") for i in range(ODOMETRY_FRAMES)]


def odometry_scans(arrays=None) -> list[np.ndarray]:
    """The stored sweeps as float32: every device registers the same points (a ray cast on CUDA rounds otherwise)."""
    if arrays is None:
        with np.load(FIXTURE) as data:
            return odometry_scans(data)
    return [unquantise(arrays, f"inputs/odometry_scan{i}").astype(np.float32) for i in range(ODOMETRY_FRAMES)]


def run_odometry(scans: list[np.ndarray], device: str) -> np.ndarray:
    from kdd_warp.odometry.config import OdometryConfig
    from kdd_warp.odometry.pipeline import KDDOdometry

    odometry = KDDOdometry(OdometryConfig(mode="icp"), device=device)
    for scan in scans:
        odometry.register_frame(_t(scan, device))
    return np.stack(odometry.poses)


def odometry_case(device: str) -> dict[str, np.ndarray]:
    return {"poses": run_odometry(odometry_scans(), device)}


def odometry_sensitivity(scans: list[np.ndarray], poses: np.ndarray) -> float:
    """The most any pose entry moves on the CPU when every input coordinate moves by one float32 ulp (a random
    sign per coordinate; the largest of ``ULP_DRAWS`` draws): the pipeline's own amplification of a rounding
    difference."""
    rng = np.random.default_rng(0)
    moved = 0.0
    for _ in range(ULP_DRAWS):
        nudged = [np.nextafter(s, np.where(rng.random(s.shape) < 0.5, -np.inf, np.inf).astype(np.float32))
                  for s in scans]
        moved = max(moved, float(np.abs(run_odometry(nudged, "cpu") - poses).max()))
    return moved


CASES: dict[str, Callable[[str], dict[str, np.ndarray]]] = {
    "radius": radius_case,
    "knn": knn_case,
    "subsample": subsample_case,
    "kpconv": kpconv_case,
    "normals_fpfh": normals_fpfh_case,
    "matching": matching_case,
    "ransac": ransac_case,
    "icp": icp_case,
    "icp_run": icp_run_case,
    "odometry": odometry_case,
}


def write() -> None:
    arrays = {k: v for scan in simulate_odometry_scans() for k, v in scan.items()}
    FIXTURE.parent.mkdir(exist_ok=True)
    np.savez_compressed(FIXTURE, **arrays)  # the inputs first: the odometry case reads them back
    arrays.update({f"{name}/{key}": value for name, case in CASES.items() for key, value in case("cpu").items()})
    arrays["inputs/odometry_sensitivity"] = np.array(odometry_sensitivity(odometry_scans(arrays),
                                                                          arrays["odometry/poses"]))
    np.savez_compressed(FIXTURE, **arrays)
    print(f"wrote {FIXTURE} ({FIXTURE.stat().st_size / 1024:.0f} KiB, {len(arrays)} arrays; odometry sensitivity "
          f"{float(arrays['inputs/odometry_sensitivity']):.2e})")


if __name__ == "__main__":
    write()
