"""Synthetic LiDAR: the ray-cast kernel against brute-force ray/triangle intersection, and the generator."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from kdd_warp import _warp
from kdd_warp.datasets import KittiSequence, SyntheticScene, generate_sequence, simulate_scan
from kdd_warp.datasets.synthetic import ALBEDO, GROUND, MATERIALS, MIN_PARKING_HALF_WIDTH, SENSORS, cached_sequence
from kdd_warp.ops.raycast import build_mesh, cast_sweep

N_AZ = 600  # coarse sweeps keep the tests fast


@wp.kernel
def _surface_distance(mesh: wp.uint64, points: wp.array(dtype=wp.vec3), out: wp.array(dtype=float)):
    tid = wp.tid()
    q = wp.mesh_query_point_no_sign(mesh, points[tid], 1.0e4)
    out[tid] = wp.length(wp.mesh_eval_position(mesh, q.face, q.u, q.v) - points[tid])


def surface_distance(scene, world_points: np.ndarray) -> np.ndarray:
    """Distance of world points to the scene mesh (closest-point query, independent of ray casting)."""
    pts = wp.array(world_points.astype(np.float32), dtype=wp.vec3, device="cpu")
    out = wp.empty(len(world_points), dtype=float, device="cpu")
    wp.launch(_surface_distance, len(world_points), inputs=[scene.mesh("cpu").id, pts, out], device="cpu")
    return out.numpy()


def rings(points: np.ndarray, sensor: str) -> np.ndarray:
    """The ring of each return; asserts that its elevation is the ring's to 1e-5 rad."""
    table = np.deg2rad(SENSORS[sensor])
    elevation = np.arctan2(points[:, 2], np.linalg.norm(points[:, :2], axis=1))
    ring = np.abs(elevation[:, None] - table[None]).argmin(axis=1)
    np.testing.assert_allclose(elevation, table[ring], atol=1e-5)
    return ring


def _brute_force(origins, dirs, tri, max_t):
    """Nearest ray/triangle hit in float64 (Möller–Trumbore) and whether it is ambiguous (edge or tie)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    e1, e2 = b - a, c - a
    p = np.cross(dirs[:, None], e2[None])
    det = np.einsum("rfk,fk->rf", p, e1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        s = origins[:, None] - a[None]
        u = np.einsum("rfk,rfk->rf", s, p) * inv
        q = np.cross(s, e1[None])
        v = np.einsum("rk,rfk->rf", dirs, q) * inv
        t = np.einsum("fk,rfk->rf", e2, q) * inv
    margin = np.minimum(np.minimum(u, v), 1 - u - v)
    valid = (np.abs(det) > 1e-12) & (margin >= 0) & (t >= 0) & (t <= max_t)
    t = np.where(valid, t, np.inf)
    order = np.argsort(t, axis=1)
    best = order[:, 0]
    rows = np.arange(len(dirs))
    t_best, t_second = t[rows, best], t[rows, order[:, 1]]
    near_edge = np.abs(margin[rows, best]) < 1e-4
    grazing_any = ((np.abs(margin) < 1e-4) & (t >= 0) & (t <= max_t)).any(axis=1)
    ambiguous = near_edge | (np.abs(t_second - t_best) < 1e-4) | grazing_any
    return t_best, best, ambiguous


def test_cast_sweep_matches_brute_force(device):
    rng = np.random.default_rng(0)
    # Random triangles in a box, plus a large ground triangle and a degenerate (zero-area) one.
    tri = rng.uniform(-5, 5, size=(60, 3, 3))
    tri[0] = [[-50, -50, -2], [50, -50, -2], [0, 80, -2]]
    tri[1] = [[1, 1, 1], [1, 1, 1], [2, 2, 2]]
    vertices = tri.reshape(-1, 3).astype(np.float32)
    mesh = build_mesh(vertices, np.arange(len(vertices)).reshape(-1, 3), _warp.device_name(device))
    n_az, elevations = 97, np.deg2rad(np.linspace(40, -60, 23))
    azimuths = rng.uniform(-np.pi, np.pi, n_az)
    poses = np.tile(np.eye(4), (n_az, 1, 1))
    poses[:, :3, 3] = rng.uniform(-1, 1, size=(n_az, 3))
    yaw = rng.uniform(-1, 1, n_az)
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
    albedo = rng.uniform(0.1, 1.0, len(tri)).astype(np.float32)
    n = n_az * len(elevations)
    max_range, min_range = 40.0, 0.5
    out = cast_sweep(mesh, albedo, poses, azimuths, elevations, min_range=min_range, max_range=max_range)
    col, ring = np.divmod(np.arange(n), len(elevations))
    az32, el32 = azimuths.astype(np.float32)[col].astype(np.float64), elevations.astype(np.float32)[ring]
    local = np.stack([np.cos(el32) * np.cos(az32), np.cos(el32) * np.sin(az32), np.sin(el32)], axis=1)
    dirs = np.einsum("rij,rj->ri", poses[col, :3, :3], local)
    t, face, ambiguous = _brute_force(poses[col, :3, 3], dirs, tri, max_range)
    expect_hit = np.isfinite(t) & (t >= min_range)
    clear = ~ambiguous & (np.abs(t - min_range) > 1e-3)
    hit = out.hit
    assert clear.mean() > 0.9 and 300 < expect_hit[clear].sum() < clear.sum() - 300
    np.testing.assert_array_equal(hit[clear], expect_hit[clear])
    both = clear & expect_hit
    pts = out.points.astype(np.float64)
    np.testing.assert_allclose(pts[both], local[both] * t[both, None], atol=2e-4)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True).clip(1e-30)
    cos = np.abs(np.einsum("rk,rk->r", normals[face[both]], dirs[both]))
    np.testing.assert_allclose(out.intensity[both], albedo[face[both]] * (0.3 + 0.7 * cos), atol=1e-4)
    np.testing.assert_array_equal(out.face[both], face[both])
    assert not hit[~expect_hit & clear].any() and (out.face[~hit] == -1).all()


def test_cast_sweep_range_noise(device):
    plane = np.array([[-1e3, -1e3, -2], [1e3, -1e3, -2], [0, 1e3, -2]], dtype=np.float32)
    mesh = build_mesh(plane, np.arange(3).reshape(1, 3), _warp.device_name(device))
    n_az, el = 4000, np.full(1, -np.pi / 2)  # straight down: true range 2
    poses = np.tile(np.eye(4), (n_az, 1, 1))
    outs = []
    for sigma in (0.0, 0.05):
        out = cast_sweep(mesh, np.ones(1), poses, np.zeros(n_az), el, min_range=0.1, max_range=100.0,
                         range_noise=sigma, seed=7)
        assert out.hit.all()
        outs.append(-out.points[:, 2].astype(np.float64))
    np.testing.assert_allclose(outs[0], 2.0, atol=1e-5)
    err = outs[1] - 2.0
    assert abs(err.mean()) < 0.005 and 0.045 < err.std() < 0.055


@pytest.fixture(scope="module")
def scene():
    return SyntheticScene(seed=3, n_frames=4)


def test_scan_shapes_rings_timestamps(scene):
    pose = scene.trajectory.poses(scene.frame_time(1))[0]
    frame = simulate_scan(scene, pose, n_azimuth=2000)
    n = frame.points.shape[0]
    assert 100_000 <= n <= 128_000  # 64 x 2000 rays minus sky and the ego vehicle
    assert frame.points.dtype == np.float32 and frame.points.shape == (n, 3)
    assert frame.timestamps.shape == (n,) and frame.intensity.shape == (n,)
    assert frame.timestamps.min() > 0.0 and frame.timestamps.max() == 1.0
    assert np.all(np.diff(frame.timestamps) >= 0)  # firing order
    np.testing.assert_array_equal(frame.pose, pose)
    r = np.linalg.norm(frame.points.astype(np.float64), axis=1)
    assert r.min() >= 2.5 and r.max() <= scene.max_range
    assert np.unique(rings(frame.points, "hdl64")).size == 64
    assert 0.0 < frame.intensity.min() and frame.intensity.max() <= 1.0


@pytest.mark.parametrize("sensor", sorted(SENSORS))
def test_sensor_rings(scene, sensor):
    """Every return lies on one of the sensor's ring elevations, and every ring that looks at the scene returns."""
    pose = scene.trajectory.poses(scene.frame_time(1))[0]
    frame = simulate_scan(scene, pose, n_azimuth=N_AZ, sensor=sensor)
    table = SENSORS[sensor]
    assert np.unique(rings(frame.points, sensor)).size >= (table < 0).sum()  # every downward ring hits the ground
    assert frame.points.shape[0] <= N_AZ * table.size


def test_narrow_street_is_closer(scene):
    """A narrow road with buildings at the kerb cuts the far returns of the default street (the ground near the
    car is the same, so the 90th percentile of the range, not the median, shows it)."""
    narrow = SyntheticScene(seed=3, n_frames=4, road_half_width=3.5, building_setback=(0.5, 2.0),
                            sensor_height=1.9)
    ranges = []
    for sc in (scene, narrow):
        pose = sc.trajectory.poses(sc.frame_time(1))[0]
        ranges.append(np.percentile(np.linalg.norm(simulate_scan(sc, pose, n_azimuth=N_AZ).points, axis=1), 90))
    assert ranges[1] < 0.8 * ranges[0]
    assert np.isclose(narrow.trajectory.poses([0.0])[0, 2, 3], 1.9, atol=0.05)


def test_alley_has_no_parked_cars(scene):
    car = ALBEDO["car"]
    assert np.any(scene.albedo == car)
    alley = SyntheticScene(seed=3, n_frames=4, road_half_width=MIN_PARKING_HALF_WIDTH - 1.0,
                           building_setback=(0.3, 1.5))
    assert not np.any(alley.albedo == car)
    pose = alley.trajectory.poses(alley.frame_time(1))[0]
    assert simulate_scan(alley, pose, n_azimuth=N_AZ).points.shape[0] > 0.5 * N_AZ * 64  # walls all around


def test_deterministic_and_seeded(scene):
    pose = scene.trajectory.poses(scene.frame_time(0))[0]
    a = simulate_scan(scene, pose, n_azimuth=N_AZ, range_noise=0.02, seed=5)
    b = simulate_scan(SyntheticScene(seed=3, n_frames=4), pose, n_azimuth=N_AZ, range_noise=0.02, seed=5)
    np.testing.assert_array_equal(a.points, b.points)
    c = simulate_scan(scene, pose, n_azimuth=N_AZ, range_noise=0.02, seed=6)
    assert not np.array_equal(a.points, c.points)
    other = SyntheticScene(seed=4, n_frames=4)
    assert other.vertices.shape != scene.vertices.shape or not np.array_equal(other.vertices, scene.vertices)
    assert not np.allclose(other.trajectory.poses([0.4]), scene.trajectory.poses([0.4]))


def test_motion_distortion(scene):
    i = 2
    end = scene.trajectory.poses(scene.frame_time(i))[0]
    columns = scene.sweep_poses(i, N_AZ)
    assert np.linalg.norm(columns[0, :3, 3] - end[:3, 3]) > 0.7  # ~1 m travelled over the sweep
    np.testing.assert_allclose(columns[-1], end)
    moving = simulate_scan(scene, end, columns, n_azimuth=N_AZ)
    column = np.round(moving.timestamps * N_AZ).astype(int) - 1
    assert np.all(moving.timestamps == (column + 1) / N_AZ)
    early = (moving.timestamps < 0.5) & (moving.points[:, 2] > -1.0)  # off the ground, where motion shows
    p = moving.points.astype(np.float64)
    raw = p @ end[:3, :3].T + end[:3, 3]
    deskewed = np.einsum("nij,nj->ni", columns[column, :3, :3], p) + columns[column, :3, 3]
    d_raw, d_deskewed = surface_distance(scene, raw[early]), surface_distance(scene, deskewed)
    # Read in the end pose, the first half of the distorted sweep is off the surfaces by up to the ~1 m
    # travelled; placed with its per-column poses (what deskewing recovers) every point is on them.
    assert np.percentile(d_raw, 90) > 0.3 and d_deskewed.max() < 1e-3
    still = simulate_scan(scene, end, n_azimuth=N_AZ)
    d_still = surface_distance(scene, still.points.astype(np.float64) @ end[:3, :3].T + end[:3, 3])
    assert d_still.max() < 1e-3


def test_material_labels(scene):
    """Each return's material is its surface's: ground points lie near the ground ribbon's heights, building points
    are the farthest from the road; every material of the street shows up; albedo follows the material."""
    np.testing.assert_array_equal(scene.albedo, np.array([ALBEDO[m] for m in MATERIALS], np.float32)[scene.materials])
    pose = scene.trajectory.poses(scene.frame_time(1))[0]
    frame = simulate_scan(scene, pose, n_azimuth=N_AZ)
    assert frame.material.shape == (frame.points.shape[0],) and frame.material.dtype == np.int64
    world = frame.points.astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
    ground = np.isin(frame.material, GROUND)
    assert 0.3 < ground.mean() < 0.9
    assert world[ground, 2].max() < 1.3 and np.percentile(world[~ground, 2], 90) > 1.5  # terrain reaches 1.15 m
    named = {MATERIALS[m] for m in np.unique(frame.material)}
    assert {"road", "sidewalk", "terrain", "building"} <= named
    road = frame.material == MATERIALS.index("road")
    assert np.abs(world[road, 2]).max() < 0.05  # the road is the z = 0 strip


def test_cached_sequence_written_once(tmp_path, monkeypatch):
    """One folder per parameter set, written once (complete or not at all), reused by later calls."""
    monkeypatch.setenv("KDD_WARP_CACHE", str(tmp_path / "cache"))
    first, generated = cached_sequence(n_frames=2, seed=1, n_azimuth=N_AZ)
    assert generated and first.parent == tmp_path / "cache" / "synthetic"
    assert len(KittiSequence(first)) == 2 and (first / "parameters.json").is_file()
    stamp = (first / "poses.txt").stat().st_mtime_ns
    again, generated = cached_sequence(n_frames=2, seed=1, n_azimuth=N_AZ)
    assert again == first and not generated and (first / "poses.txt").stat().st_mtime_ns == stamp
    other, generated = cached_sequence(n_frames=2, seed=2, n_azimuth=N_AZ)
    assert generated and other != first
    assert sorted(p.name for p in first.parent.iterdir()) == sorted([first.name, other.name])  # no partial folder
    elsewhere, _ = cached_sequence(n_frames=2, seed=1, n_azimuth=N_AZ, root=tmp_path / "root")
    assert elsewhere.parent == tmp_path / "root" / "synthetic"


def test_generate_sequence_round_trip(tmp_path):
    out = generate_sequence(tmp_path / "seq", n_frames=3, seed=1, n_azimuth=N_AZ, motion_distortion=True)
    seq = KittiSequence(out)
    assert len(seq) == 3 and seq.poses.shape == (3, 4, 4)
    np.testing.assert_allclose(seq.poses[0], np.eye(4), atol=1e-9)
    step = np.linalg.norm(np.diff(seq.poses[:, :3, 3], axis=0), axis=1)
    assert np.all((step > 0.8) & (step < 1.2))  # ~10 m/s at 10 Hz
    np.testing.assert_allclose(seq.times, [0.0, 0.1, 0.2])
    frames = list(seq)
    for f in frames:
        assert f.timestamps is not None and 0.0 < f.timestamps.min() and f.timestamps.max() <= 1.0
        assert f.points.shape[0] > 30_000
    # Ground truth is consistent with the scans: frame 1's last columns (cast within ~1 cm of the end
    # pose), mapped by T_0_1 into frame 0 and by frame 0's world pose, lie on the scene's surfaces.
    scene = SyntheticScene(seed=1, n_frames=3)
    world0 = scene.trajectory.poses(scene.frame_time(0))[0] @ np.linalg.inv(seq.poses[0])
    late = (frames[1].timestamps > 0.99) & (frames[1].points[:, 2] > -1.0)
    t_w1 = world0 @ seq.poses[1]
    p = frames[1].points[late].astype(np.float64)
    assert surface_distance(scene, p @ t_w1[:3, :3].T + t_w1[:3, 3]).max() < 0.03
    t_w0 = world0 @ seq.poses[0]
    assert np.median(surface_distance(scene, p @ t_w0[:3, :3].T + t_w0[:3, 3])) > 0.1


def test_bad_arguments(scene, tmp_path):
    pose = np.eye(4)
    with pytest.raises(ValueError, match="pose"):
        simulate_scan(scene, np.eye(3))
    with pytest.raises(ValueError, match="column_poses"):
        simulate_scan(scene, pose, np.zeros((5, 4, 4)), n_azimuth=N_AZ)
    with pytest.raises(ValueError, match="range_noise"):
        simulate_scan(scene, pose, range_noise=-1.0)
    with pytest.raises(ValueError, match="pose"):
        simulate_scan(scene, np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="n_azimuth"):
        simulate_scan(scene, pose, n_azimuth=0)
    with pytest.raises(ValueError, match="sensor"):
        simulate_scan(scene, pose, n_azimuth=N_AZ, sensor="hdl128")
    with pytest.raises(ValueError, match="unsupported device"):
        simulate_scan(scene, pose, n_azimuth=N_AZ, device="meta")
    assert [_warp.device_name(d) for d in ("cpu", "cuda:1")] == ["cpu", "cuda:1"]  # torch-style names accepted
    with pytest.raises(ValueError, match="n_frames"):
        generate_sequence(tmp_path, n_frames=0)
    with pytest.raises(TypeError, match="n_frames"):
        generate_sequence(tmp_path, n_frames=2.5)


def test_scan_agrees_across_devices(scene, device, warp_cpu):
    """The same sweep cast on ``device`` and on the CPU (its own BVH build): the same returns."""
    end = scene.trajectory.poses(scene.frame_time(2))[0]
    columns = scene.sweep_poses(2, N_AZ)
    cpu = simulate_scan(scene, end, columns, n_azimuth=N_AZ, device="cpu")
    other = simulate_scan(scene, end, columns, n_azimuth=N_AZ, device=device)
    assert abs(len(other.points) - len(cpu.points)) <= 0.001 * len(cpu.points)
    if len(other.points) == len(cpu.points):
        np.testing.assert_allclose(other.points, cpu.points, atol=1e-3)
        np.testing.assert_array_equal(other.timestamps, cpu.timestamps)
    p = other.points.astype(np.float64)
    column = np.round(other.timestamps * N_AZ).astype(int) - 1
    world = np.einsum("nij,nj->ni", columns[column, :3, :3], p) + columns[column, :3, 3]
    assert surface_distance(scene, world).max() < 1e-3
