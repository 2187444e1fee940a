"""Every op gives at 1e3, 1e5 and 5e6 m from the origin the answers it gives at the origin, checked against float64
references, on every device under test; scalar arguments that a kernel could not hold raise; the long ICP-mode drive.

Tolerances. The ops subtract a float64 origin near the data before any float32 cast, so an offset ``o`` perturbs
the local coordinates only by the float64 rounding of ``p + o`` and ``(p + o) − origin``: at most
``2 · ulp(5e6) / 2 ≈ 1e-9`` m. Everything after that sees the same local float32 coordinates as at the origin
up to that perturbation, so a search answer may only differ from the float64 reference where float32 itself is
ambiguous (the ``assert_neighbors_match`` band of ``1e-7·(1 + |p|)`` around ties and the radius, with ``|p|`` the
unshifted coordinates), voxels are ``floor(p / v)`` of the float64 world coordinates exactly, and an ICP estimate
moves by a float64 effect (``≪ 1e-6`` m).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import real_pairs
import torch
from clouds import lidar_scan, uniform
from neighbor_reference import assert_neighbors_match, knn_reference, radius_reference, subsample_reference

from kdd_warp import grid_subsample, icp, knn, radius_neighbors, register
from kdd_warp.datasets.synthetic import SyntheticScene, simulate_scan
from kdd_warp.odometry.config import OdometryConfig
from kdd_warp.odometry.pipeline import KDDOdometry
from kdd_warp.se3 import se3_exp
from kdd_warp.structures.voxel_map import VoxelHashMap

OFFSETS = (0.0, 1e3, 1e5, 5e6)
# The long drive (bench/long_drive.py runs it beside KISS-ICP): 30 m/s at 10 Hz, 3 m a sweep from a standing start,
# an HDL-64 with 360 azimuth columns (~22 k points a sweep; sparser sweeps lose the first, unprimed step).
DRIVE_SEED, DRIVE_SPEED, DRIVE_AZIMUTH, DRIVE_FRAMES = 5, 30.0, 360, 1050


def on(a: np.ndarray, device: str) -> torch.Tensor:
    """``a`` as a tensor on ``device``."""
    return torch.from_numpy(np.ascontiguousarray(a)).to(device)


def offset_vector(off: float) -> np.ndarray:
    """A UTM-like offset: every axis far out, with different magnitudes."""
    return np.array([off, -0.9 * off, 0.01 * off])


@pytest.mark.parametrize("off", OFFSETS)
def test_icp_same_estimate_far_from_origin(off, device):
    """The issue's 4 m cloud, moved by 2 cm and turned by 1°: the exact answer at every offset (before: identity,
    "degenerate", from 300 m)."""
    rng = np.random.default_rng(0)
    tgt = rng.uniform(0, 4, (5000, 3))
    T = se3_exp(np.array([0.02, -0.01, 0.005, 0.0, 0.0, math.radians(1.0)]))
    src = (tgt - T[:3, 3]) @ T[:3, :3]  # T · src = tgt exactly
    o = offset_vector(off)
    S = np.eye(4)
    S[:3, 3] = o
    r = icp(on(src + o, device), on(tgt + o, device), max_correspondence_distance=0.3)
    assert r.converged and not r.info["degenerate"]
    local = np.linalg.inv(S) @ r.transformation @ S  # the estimate between the unshifted clouds
    np.testing.assert_allclose(local, T, atol=1e-6)
    assert r.fitness == 1.0 and r.inlier_rmse < 1e-6


def test_icp_scalar_ranges():
    p = torch.rand(100, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match="2\\^31"):
        icp(p, p, max_iterations=2**31)  # before: wrapped to one iteration in the int32 kernel argument
    with pytest.raises(ValueError, match="max_correspondence_distance"):
        icp(p, p, max_correspondence_distance=1e30)
    with pytest.raises(ValueError, match="init"):
        icp(p, p, init=se3_exp(np.array([1e12, 0, 0, 0, 0, 0])))
    for huge in (1e10, 1e39):  # before, near 1e39: NaN search boxes
        with pytest.raises(ValueError, match="beyond"):
            icp(p + huge, p + huge)
        with pytest.raises(ValueError, match="beyond"):
            knn(p + huge, p, 2)
        with pytest.raises(ValueError, match="beyond"):
            radius_neighbors(p, p + huge, 0.1, 2)
        with pytest.raises(ValueError, match="beyond"):
            grid_subsample(p + huge, 0.1)
    with pytest.raises(ValueError, match="radius"):
        radius_neighbors(p, p, 1e30, 2)


@pytest.mark.parametrize("off", OFFSETS)
def test_search_same_rows_far_from_origin(off, device):
    """Radius and kNN rows at an offset match the float64 search of the unshifted clouds (before, at 1e5 m: 74 of
    5000 radius rows and 119 of 4000 kNN rows differed in bench/far_origin.py's cloud)."""
    supports = uniform(4000, 1, extent=10.0)
    queries = supports[:600] + np.random.default_rng(2).normal(0, 0.05, (600, 3))
    o = offset_vector(off)
    q, s = on(queries + o, device), on(supports + o, device)
    idx = radius_neighbors(q, s, 0.5, 48).cpu()
    ref_idx, ref_dist, _ = radius_reference(queries, supports, 0.5, 48)
    assert_neighbors_match(idx.numpy(), ref_idx, ref_dist, queries, supports, radius=0.5)
    kidx, kdist = (t.cpu() for t in knn(q, s, 8))
    ref_idx, ref_dist = knn_reference(queries, supports, 8)
    assert_neighbors_match(kidx.numpy(), ref_idx, ref_dist, queries, supports)
    np.testing.assert_allclose(kdist.numpy(), ref_dist, atol=1e-5)


@pytest.mark.parametrize("off", OFFSETS)
def test_subsample_same_voxels_far_from_origin(off, device):
    """Voxels are ``floor(p / v)`` of the float64 world coordinates at any offset, barycentres within float32
    rounding of offsets inside a voxel (before, at 1e5 m: barycentres 6 mm off; at 5e6 m 1461 of 20000 points
    in another voxel)."""
    pts = lidar_scan(4, beams=16, columns=600, origin=(3.0, -2.0, 1.5))
    v = 0.3
    o = np.round(offset_vector(off) / v) * v  # a whole number of voxels: the same voxels as at the origin
    shifted = pts.astype(np.float64) + o
    sub, lengths, inverse = (t.cpu() for t in grid_subsample(on(shifted, device), v))
    ref_inverse, _, ref_lengths = subsample_reference(shifted, v)
    np.testing.assert_array_equal(inverse.numpy(), ref_inverse)
    np.testing.assert_array_equal(lengths.numpy(), ref_lengths)
    np.testing.assert_array_equal(inverse.numpy(), subsample_reference(pts, v)[0])  # the same as at the origin
    mean = np.stack([np.bincount(ref_inverse, shifted[:, i]) for i in range(3)], 1) / np.bincount(ref_inverse)[:, None]
    # float32 sums of offsets within a voxel (|d| < √3 v), plus the float64 rounding of the offset
    np.testing.assert_allclose(sub.numpy(), mean, atol=1e-5 * v + 1e-9 * (1 + abs(off)), rtol=0)
    for mode in ("first", "center_nearest"):
        _, _, inv = grid_subsample(on(shifted, device), v, mode=mode)
        np.testing.assert_array_equal(inv.cpu().numpy(), ref_inverse)


def test_knn_rows_complete_for_any_query(device):
    """The issue's example, and queries far outside the support box: full rows whenever the cloud has ≥ k points
    (before: padding ``N`` / ``inf`` once the growing radius passed the support cloud's diagonal)."""
    idx, d = (t.cpu() for t in knn(on(np.array([[1.0, 0, 0], [0.0, 5, 0]]), device),
                                   on(np.array([[0.0, 0, 0], [0.1, 0, 0]]), device), 2))
    assert idx.tolist() == [[1, 0], [0, 1]]
    np.testing.assert_allclose(d[1].numpy(), [5.0, math.hypot(5.0, 0.1)], rtol=1e-6)
    rng = np.random.default_rng(3)
    supports = rng.uniform(0, 1, (500, 3))
    queries = rng.normal(0, 1, (200, 3)) * np.array([[1.0], [30.0], [3e4], [3e6]]).repeat(50, 0)
    kidx = knn(on(queries, device), on(supports, device), 7)[0].cpu()
    ref_idx, ref_dist = knn_reference(queries, supports, 7)
    assert (kidx.numpy() < len(supports)).all()
    near = np.abs(queries).max(1) < 100  # far queries: many supports tie within float32 at 3e6 m
    assert_neighbors_match(kidx.numpy()[near], ref_idx[near], ref_dist[near], queries[near], supports)


@pytest.mark.parametrize("off", OFFSETS)
def test_voxel_map_same_answers_far_from_origin(off, device):
    """A map built and queried at an offset (after re-centring on it) answers as at the origin."""
    rng = np.random.default_rng(4)
    pts = rng.uniform(-20, 20, (3000, 3))
    queries = rng.uniform(-20, 20, (500, 3))
    o = np.round(offset_vector(off))  # whole voxels (v = 1 m): the same voxels as at the origin
    answers = []
    for shift in (np.zeros(3), o):
        m = VoxelHashMap(voxel_size=1.0, max_points_per_voxel=5, max_range=100.0, device=device)
        m.recenter(shift)
        m.insert(on(pts + shift, device))
        out = m.nearest(on(queries + shift, device))
        answers.append((out.distance.cpu().numpy(), out.point.cpu().numpy() - shift, m.num_voxels,
                        m.num_points))
    (d0, p0, v0, n0), (d1, p1, v1, n1) = answers
    assert (v0, n0) == (v1, n1)
    np.testing.assert_allclose(d1, d0, atol=1e-5)  # float32 local coordinates within 40 m of the origin
    np.testing.assert_allclose(p1, p0, atol=1e-5)


def test_voxel_map_keys_never_alias(device):
    """Keys cover ±2²⁰ voxels around the local origin; beyond, inserts raise and queries find nothing (before: a
    point 104.9 km away at v = 5 cm was a neighbour)."""
    m = VoxelHashMap(voxel_size=0.05, max_range=50.0, device=device)
    m.insert(torch.zeros(1, 3, dtype=torch.float64, device=device))
    far = torch.tensor([[2**21 * 0.05, 0.0, 0.0]], dtype=torch.float64, device=device)
    assert math.isinf(float(m.nearest(far).distance[0]))
    with pytest.raises(ValueError, match="keys' range"):
        m.insert(far)
    m.recenter(far[0].cpu().numpy())  # the map follows: the old point is out of range and dropped, the far one fits
    m.insert(far)
    assert m.num_points == 1 and float(m.nearest(far).distance[0]) == 0.0


def test_voxel_map_recenter_keeps_contents(device):
    """Re-centring moves keys and local coordinates by whole voxels: world points, surfels and answers stay."""
    rng = np.random.default_rng(5)
    ground = np.column_stack([rng.uniform(-30, 30, (4000, 2)), rng.normal(0, 0.005, 4000)])
    pts = np.concatenate([ground, rng.uniform(-30, 30, (1000, 3))])
    m = VoxelHashMap(voxel_size=1.0, max_range=100.0, device=device)
    m.insert(on(pts, device))
    before = (np.sort(m.points().cpu().numpy(), 0), np.sort(m.surfels()[0].cpu().numpy(), 0), m.num_surfels)
    q = on(rng.uniform(-30, 30, (300, 3)), device)
    d_before = m.nearest(q).distance.cpu().numpy()
    m.recenter([37.3, -12.6, 4.4])
    np.testing.assert_array_equal(m.origin, [37.0, -13.0, 4.0])
    after = (np.sort(m.points().cpu().numpy(), 0), np.sort(m.surfels()[0].cpu().numpy(), 0), m.num_surfels)
    np.testing.assert_allclose(after[0], before[0], atol=1e-5)
    np.testing.assert_allclose(after[1], before[1], atol=1e-5)
    assert after[2] == before[2]
    np.testing.assert_allclose(m.nearest(q).distance.cpu().numpy(), d_before, atol=1e-5)


@pytest.mark.data
def test_register_real_pair_shifted():
    """The car pair of ../shared/data shifted by 1e5 m lands where it lands unshifted (before: 0.29 m, 0.6° apart
    with the fine ICP stage degenerate)."""
    source, target, _ = real_pairs.load("libpointmatcher_car_pair")
    base = register(torch.from_numpy(source), torch.from_numpy(target), descriptor="fpfh")
    o = offset_vector(1e5)
    S = np.eye(4)
    S[:3, 3] = o
    r = register(torch.from_numpy(source + o), torch.from_numpy(target + o), descriptor="fpfh")
    assert base.converged and r.converged
    assert all(not s["degenerate"] for s in r.info["icp"])
    E = np.linalg.inv(base.transformation) @ np.linalg.inv(S) @ r.transformation @ S
    # both ICP stages stop at ‖ξ‖ < 1e-4 from starts that float32 near-ties may move: agreement well below that
    assert np.linalg.norm(E[:3, 3]) < 1e-4 and np.degrees(np.arccos(min(1.0, (np.trace(E[:3, :3]) - 1) / 2))) < 1e-3


def drive(n_frames: int = DRIVE_FRAMES) -> tuple[list[np.ndarray], np.ndarray]:
    """``(sweeps, ground-truth T_lidar0_lidar)`` of the generated drive (no motion distortion, 1 cm range noise)."""
    scene = SyntheticScene(seed=DRIVE_SEED, n_frames=n_frames, speed=DRIVE_SPEED, rate_hz=10.0)
    world = scene.trajectory.poses(scene.frame_time(np.arange(n_frames)))
    sweeps = [simulate_scan(scene, world[i], None, DRIVE_AZIMUTH, 0.01, seed=i).points for i in range(n_frames)]
    return sweeps, np.linalg.inv(world[0]) @ world


def path_length(gt: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())


@pytest.mark.slow
def test_long_icp_drive(device):
    """A 3.1 km generated drive in ICP mode: no lost frame, final error below 1 % of the distance (before: from
    ~1.3 km every frame lost on a 900-frame drive), and the map's local frame followed the sensor."""
    sweeps, gt = drive()
    odo = KDDOdometry(OdometryConfig(mode="icp"), device=device)
    for s in sweeps:
        odo.register_frame(on(s, device))
    length = path_length(gt)
    error = float(np.linalg.norm(odo.poses[-1][:3, 3] - gt[-1][:3, 3]))
    assert length > 3000.0
    assert not any(r.lost for r in odo.frames)
    assert error < 0.01 * length, error
    assert np.linalg.norm(odo.map.origin - odo.poses[-1][:3, 3]) <= odo.map.recenter_distance + 1.0


def test_key_ranges_checked_at_construction():
    """A map or a scan crop whose range spans more voxels than the keys hold is refused (keys would alias)."""
    from kdd_warp.structures.sweep import ScanPreprocessor

    with pytest.raises(ValueError, match="2\\^20"):
        VoxelHashMap(voxel_size=0.05, max_range=6e4)
    with pytest.raises(ValueError, match="alias"):
        ScanPreprocessor(0.0, 1e6, 0.5, 1.5, torch.device("cpu"))
    VoxelHashMap(voxel_size=0.05, max_range=1e4)  # within range


@pytest.mark.parametrize("off", OFFSETS[1:])
def test_normals_and_fpfh_same_far_from_origin(off, device):
    """Normals (float64 covariances on local-frame neighbourhoods) agree to 1e-9 and FPFH histograms to 1e-6 with
    the unshifted cloud's. A Darboux feature within the float64 rounding of ``p + o`` (1e-9 m at 5e6 m) of a bin edge
    moves a count of one SPFH, and that SPFH enters the FPFH of its ~50 neighbours: at 5e6 m, 72 of 20 000 rows
    (one or two flips) differed when this was written; at most 1 % may."""
    from kdd_warp import estimate_normals, fpfh

    p = on(lidar_scan(seed=4)[:20_000].astype(np.float64), device)
    o = on(offset_vector(off), device)
    ref, far = estimate_normals(p, k=16), estimate_normals(p + o, k=16, viewpoint=o.cpu())
    torch.testing.assert_close(far.normals, ref.normals, atol=1e-9, rtol=0)
    h_ref, h_far = fpfh(p, ref.normals, 1.0, 50), fpfh(p + o, far.normals, 1.0, 50)
    differ = (h_far - h_ref).abs().amax(dim=1) > 1e-6
    assert int(differ.sum()) <= p.shape[0] // 100, int(differ.sum())


@pytest.mark.parametrize("off", OFFSETS[1:])
def test_kpconv_same_features_far_from_origin(off, device):
    """KPConv sees only offsets ``s − q`` of float64 points. Each carries the float64 rounding of ``p + o``
    (≈ 1.1e-16·|o|), and the features are Lipschitz in the offsets with constant ``Σ|w||f| / σ`` (~1e2–1e3 here):
    the features at the origin within 1e-13·|o| (5e-7 at 5e6 m; 1e-7 seen)."""
    from kdd_warp import kpconv

    rng = np.random.default_rng(1)
    s = on(rng.uniform(0, 3, (2000, 3)), device)
    q = s[:500]
    nb = radius_neighbors(s, s, 0.6, 16)[:500]
    feats = on(rng.normal(size=(2000, 8)), device)
    kp = on(rng.normal(0, 0.3, (15, 3)), device)
    w = on(rng.normal(size=(15, 8, 4)), device)
    o = on(offset_vector(off), device)
    ref = kpconv(q, s, nb, feats, kp, w, 0.4)
    torch.testing.assert_close(kpconv(q + o, s + o, nb, feats, kp, w, 0.4), ref, atol=1e-13 * off, rtol=0)


@pytest.mark.parametrize("off", OFFSETS[1:])
def test_ransac_same_transform_far_from_origin(off, device):
    """RANSAC scores hypotheses in float32 relative to each point set's box centre: the same inlier set as at the
    origin, and the estimate, moved back to the unshifted frames, within 1e-6 of it (half the correspondences are
    outliers)."""
    from kdd_warp import ransac_register

    rng = np.random.default_rng(2)
    src = rng.uniform(0, 20, (2000, 3))
    T = se3_exp(np.array([0.5, -0.2, 0.1, 0.02, -0.01, 0.3]))
    tgt = src @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.01, src.shape)
    tgt[1000:] = rng.uniform(0, 20, (1000, 3))
    pairs = torch.arange(2000, device=device).repeat(2, 1).T
    ref = ransac_register(on(src, device), on(tgt, device), pairs, 20_000, inlier_threshold=0.05)
    o = offset_vector(off)
    S = np.eye(4)
    S[:3, 3] = o
    far = ransac_register(on(src + o, device), on(tgt + o, device), pairs, 20_000, inlier_threshold=0.05)
    assert far.converged and np.array_equal(np.asarray(far.inliers), np.asarray(ref.inliers))
    np.testing.assert_allclose(np.linalg.inv(S) @ far.transformation @ S, ref.transformation, atol=1e-6)
