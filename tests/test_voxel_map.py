"""VoxelHashMap against a sequential numpy/dict reference: insertion, gating, surfels, removal, queries."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import warp as wp
from kdd_warp.kernels import gauss_newton as GN

from kdd_warp import _warp
from kdd_warp.datasets.io import write_map_ply
from kdd_warp.ops.icp import icp_normal_equations
from kdd_warp.se3 import se3_exp
from kdd_warp.structures.gauss_newton import RANK_TOL
from kdd_warp.structures.voxel_map import VoxelHashMap

wp.set_module_options({"enable_backward": False})


@wp.kernel
def _rank_checks(A: wp.array(dtype=wp.spatial_matrixd), rank_tol: wp.float64, out: wp.array2d(dtype=wp.int32)):
    """Per matrix: ``[GN.degenerate, the Jacobi eigenvalue test]`` (0/1)."""
    i = wp.tid()
    out[i, 0] = wp.where(GN.degenerate(A[i], rank_tol), 1, 0)
    lo, hi = GN.eigenvalue_range(A[i])
    out[i, 1] = wp.where(not hi > wp.float64(0.0) or lo <= rank_tol * hi, 1, 0)


class ReferenceMap:
    """The map's rules, one point at a time in Python: what the map stores on every device (each voxel takes its
    points in point order, whatever the thread schedule)."""

    def __init__(self, v, n_max, min_d, tol, point_thr=np.inf, voxel_thr=np.inf, min_points=6):
        self.v, self.n_max, self.min_d2, self.tol = v, n_max, np.float32(min_d) ** 2, tol
        self.min_points = min_points
        self.point_thr, self.voxel_thr = point_thr, voxel_thr
        self.points: dict[tuple, list] = {}
        self.surfels: dict[tuple, tuple] = {}
        self.fitted: set = set()

    def insert(self, pts, unc=None):
        for i, p in enumerate(pts.astype(np.float32)):
            if unc is not None and unc[i] > self.point_thr:
                continue
            key = tuple(np.floor(p.astype(np.float64) / self.v).astype(np.int64))
            if key in self.surfels:
                continue
            if key not in self.points:
                if unc is not None and unc[i] > self.voxel_thr:
                    continue
                self.points[key] = []
            stored = self.points[key]
            if len(stored) >= self.n_max or any(np.sum((q - p) ** 2) < self.min_d2 for q in stored):
                continue
            stored.append(p)
        for key, stored in list(self.points.items()):
            if len(stored) >= self.min_points and key not in self.fitted:
                self.fitted.add(key)
                self.fit(key, np.array(stored, dtype=np.float64))

    def fit(self, key, pts):
        c = pts.mean(0)
        values, vectors = np.linalg.eigh((pts - c).T @ (pts - c))
        normal = vectors[:, 0]
        if np.abs((pts - c) @ normal).max() <= self.tol and values[1] >= (0.1 * self.v) ** 2 * len(pts):
            self.surfels[key] = (pts[np.argmin(np.sum((pts - c) ** 2, 1))], normal)
            del self.points[key]

    def remove_far(self, pos, max_range):
        for store in (self.points, self.surfels):
            for key in [k for k in store if np.linalg.norm((np.array(k) + 0.5) * self.v - pos) > max_range]:
                del store[key]

    def all_points(self):
        return np.array([p for s in self.points.values() for p in s]).reshape(-1, 3)


def sorted_rows(a):
    a = np.asarray(a, dtype=np.float64).reshape(-1, 3)
    return a[np.lexsort(a.T[::-1])]


def planar_voxels(rng, n_voxels=6, n=20, noise=0.0):
    """``n`` points on a random plane through the centre of each of ``n_voxels`` unit voxels."""
    out = []
    for k in range(n_voxels):
        normal = rng.normal(size=3)
        normal /= np.linalg.norm(normal)
        a = np.cross(normal, [1.0, 0, 0] if abs(normal[0]) < 0.9 else [0, 1.0, 0])
        a /= np.linalg.norm(a)
        b = np.cross(normal, a)
        uv = rng.uniform(-0.3, 0.3, (n, 2))
        centre = np.array([3.0 * k + 0.5, 0.5, 0.5])
        out.append(centre + uv[:, :1] * a + uv[:, 1:] * b + rng.normal(scale=noise, size=(n, 1)) * normal)
    return np.concatenate(out)


def test_insert_matches_sequential_reference(device):
    rng = np.random.default_rng(0)
    m = VoxelHashMap(voxel_size=0.7, max_points_per_voxel=5, plane_tolerance=0.01, initial_capacity=16, device=device)
    ref = ReferenceMap(0.7, 5, m.min_point_distance, 0.01)
    for _ in range(3):  # several inserts: growth by rehash, full voxels, duplicates rejected
        pts = rng.uniform(-6, 6, (3000, 3))
        m.insert(torch.tensor(pts, device=device))
        ref.insert(pts)
    np.testing.assert_array_equal(sorted_rows(m.points().cpu().numpy()), sorted_rows(ref.all_points()))
    assert m.num_voxels == len(ref.points) + len(ref.surfels)
    assert m.capacity >= 2 * m.num_voxels


def test_inserts_without_reads_match_the_reference(device):
    """Small inserts read the table's claims back only when the host's bound on them (the last count read plus a slot
    per point since) may pass the load limit: the map grows when it did before and stores what the sequential
    reference stores after every insert, and the bound never undercounts the claimed slots."""
    rng = np.random.default_rng(7)
    m = VoxelHashMap(voxel_size=0.5, max_points_per_voxel=5, plane_tolerance=0.01, initial_capacity=1024,
                     device=device)
    ref = ReferenceMap(0.5, 5, m.min_point_distance, 0.01)
    skipped, capacities = 0, set()
    for step in range(24):
        pts = rng.uniform(-6, 6, (60, 3)) + [0.4 * step, 0.0, 0.0]
        m.insert(torch.tensor(pts, device=device))
        ref.insert(pts)
        used = int(m._t["used"][0])
        assert used <= m._used_bound <= m.capacity
        skipped += m._used_bound > used  # this insert did not read its claims back
        capacities.add(m.capacity)
        np.testing.assert_array_equal(sorted_rows(m.points().cpu().numpy()), sorted_rows(ref.all_points()))
        assert m.num_voxels == len(ref.points) + len(ref.surfels)
        assert used <= 0.5 * m.capacity
    assert skipped >= 8 and len(capacities) >= 2  # both paths ran: inserts without a read, and growth


def test_load_check_later_stores_the_same_map(device):
    """The odometry's integrate leaves the load check for the claims it reads with its next Gauss-Newton result
    (``later``, then ``note_claims``): the map stores what checking at once stores, room for every point keeps each
    claim below the hard limit (none refused), and the load is back under 0.5 after each count."""
    rng = np.random.default_rng(8)
    now, later = (VoxelHashMap(voxel_size=0.5, max_points_per_voxel=5, initial_capacity=256, device=device)
                  for _ in range(2))
    for step in range(16):
        pts = torch.tensor(rng.uniform(-5, 5, (150, 3)) + [0.3 * step, 0.0, 0.0], device=device)
        pose = se3_exp(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.02 * step]))
        now.integrate(pts, pose)
        later.integrate(pts, pose, later=True)
        assert int(later.claims[0]) <= 0.75 * later.capacity
        later.note_claims(int(later.claims[0]))
        assert int(later.claims[0]) <= 0.5 * later.capacity and int(now.claims[0]) <= 0.5 * now.capacity
        np.testing.assert_array_equal(sorted_rows(later.points().cpu().numpy()),
                                      sorted_rows(now.points().cpu().numpy()))
        assert later.num_voxels == now.num_voxels and later.num_surfels == now.num_surfels
    assert later.capacity > 256


def test_insert_keeps_every_point_when_voxels_have_room(device):
    rng = np.random.default_rng(1)
    pts = rng.uniform(-50, 50, (5000, 3)).astype(np.float32)
    m = VoxelHashMap(voxel_size=1.0, max_points_per_voxel=20, min_point_distance=0.0, device=device)
    m.insert(torch.tensor(pts, device=device))
    assert m.points().device.type == device.split(":")[0]
    np.testing.assert_array_equal(sorted_rows(m.points().cpu().numpy()), sorted_rows(pts))
    assert m.num_voxels == len({tuple(k) for k in np.floor(pts.astype(np.float64)).astype(int)})


def test_full_voxels_respect_capacity_and_spacing(device):
    rng = np.random.default_rng(2)
    pts = rng.uniform(0, 2, (4000, 3))
    m = VoxelHashMap(voxel_size=1.0, max_points_per_voxel=20, min_point_distance=0.05, plane_tolerance=1e-3,
                     device=device)
    m.insert(torch.tensor(pts, device=device))
    stored = m.points().cpu().numpy()
    keys = np.floor(stored.astype(np.float64)).astype(int)
    _, counts = np.unique(keys, axis=0, return_counts=True)
    assert m.num_voxels == 8 and (counts == 20).all() and m.num_surfels == 0  # volumes are not planar
    assert np.isin(stored.astype(np.float32).view("f4,f4,f4"), pts.astype(np.float32).view("f4,f4,f4")).all()


def test_surfels_match_numpy_fit(device):
    rng = np.random.default_rng(3)
    planar = planar_voxels(rng, noise=0.002)
    bumpy = planar_voxels(rng, noise=0.05) + [0.0, 6.0, 0.0]
    pts = np.concatenate([planar, bumpy])
    m = VoxelHashMap(voxel_size=1.0, max_points_per_voxel=20, min_point_distance=0.0, plane_tolerance=0.02,
                     device=device)
    ref = ReferenceMap(1.0, 20, 0.0, 0.02)
    m.insert(torch.tensor(pts, device=device))
    ref.insert(pts)
    sp, sn = (t.cpu().numpy() for t in m.surfels())
    assert len(ref.surfels) == 6 and m.num_surfels == 6 and m.num_points == 6 * 20
    ref_sp = np.array([s[0] for s in ref.surfels.values()])
    ref_sn = np.array([s[1] for s in ref.surfels.values()])
    order, ref_order = np.lexsort(sp.T[::-1]), np.lexsort(ref_sp.T[::-1])
    np.testing.assert_array_equal(sp[order], ref_sp[ref_order].astype(np.float32))
    cos = np.abs(np.sum(sn[order] * ref_sn[ref_order], 1))
    np.testing.assert_allclose(cos, 1.0, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(sn, axis=1), 1.0, atol=1e-6)
    m.insert(torch.tensor(planar, device=device))  # surfel voxels accept no more points
    assert m.num_points == 6 * 20 and m.num_surfels == 6


def test_gating_by_uncertainty(device):
    rng = np.random.default_rng(4)
    pts = rng.uniform(-5, 5, (2000, 3))
    unc = rng.uniform(0, 1, 2000)
    m = VoxelHashMap(min_point_distance=0.0, point_max_uncertainty=0.8, voxel_max_uncertainty=0.3, device=device)
    ref = ReferenceMap(1.0, 20, 0.0, m.plane_tolerance, 0.8, 0.3)
    m.insert(torch.tensor(pts, device=device), torch.tensor(unc, device=device))
    ref.insert(pts, unc)
    np.testing.assert_array_equal(sorted_rows(m.points().cpu().numpy()), sorted_rows(ref.all_points()))
    stored = m.points().cpu().numpy()
    keep = np.isin(pts.astype(np.float32).view("f4,f4,f4"), stored.view("f4,f4,f4")).ravel()
    assert (unc[keep] <= 0.8).all()
    opened = {tuple(k) for k in np.floor(pts[unc <= 0.3]).astype(int)}
    assert {tuple(k) for k in np.floor(stored.astype(np.float64)).astype(int)} <= opened


def test_remove_far_matches_reference(device):
    rng = np.random.default_rng(5)
    pts = rng.uniform(-30, 30, (4000, 3))
    m = VoxelHashMap(voxel_size=2.0, max_range=25.0, min_point_distance=0.0, device=device)
    ref = ReferenceMap(2.0, 20, 0.0, m.plane_tolerance)
    m.insert(torch.tensor(pts, device=device))
    ref.insert(pts)
    pos = np.array([3.0, -2.0, 1.0])
    m.remove_far(pos)
    ref.remove_far(pos, 25.0)
    np.testing.assert_array_equal(sorted_rows(m.points().cpu().numpy()), sorted_rows(ref.all_points()))
    m.insert(torch.tensor(pts, device=device))  # tombstones are probed past and re-inserts work
    ref.insert(pts)
    np.testing.assert_array_equal(sorted_rows(m.points().cpu().numpy()), sorted_rows(ref.all_points()))


def test_nearest_matches_brute_force(device):
    rng = np.random.default_rng(6)
    pts = np.concatenate([rng.uniform(-4, 4, (1500, 3)), planar_voxels(rng, noise=0.0) + [0, 10.0, 0]])
    m = VoxelHashMap(voxel_size=1.0, min_point_distance=0.0, plane_tolerance=0.01, device=device)
    m.insert(torch.tensor(pts, device=device))
    stored = m.points().cpu().numpy().astype(np.float64)
    sp, sn = (t.cpu().numpy().astype(np.float64) for t in m.surfels())
    queries = np.concatenate([rng.uniform(-5, 5, (400, 3)), rng.uniform([0, 9, 0], [18, 12, 1], (100, 3)),
                              [[1e4, 1e4, 1e4]]])
    out = m.nearest(torch.tensor(queries, device=device))
    qv = np.floor(queries).astype(int)

    def brute(candidates):
        near = np.abs(np.floor(candidates)[None].astype(int) - qv[:, None]).max(-1) <= 1
        d = np.linalg.norm(queries[:, None] - candidates[None], axis=-1)
        d[~near] = np.inf
        return d.min(1) if candidates.shape[0] else np.full(len(queries), np.inf), d

    dmin, _ = brute(stored)
    np.testing.assert_allclose(out.distance.cpu().numpy(), dmin, rtol=1e-5, atol=1e-5)
    smin, sd = brute(sp)
    np.testing.assert_allclose(out.surfel_distance.cpu().numpy(), smin, rtol=1e-5, atol=1e-5)
    has = np.isfinite(smin)
    assert 0 < has.sum() < len(queries)
    np.testing.assert_allclose(out.surfel_normal.cpu().numpy()[has], sn[sd.argmin(1)[has]], atol=1e-6)
    assert not out.point[-1].any() and np.isinf(out.distance[-1].item())


def test_icp_system_equals_normal_equations_of_its_pairs(device):
    rng = np.random.default_rng(7)
    pts = np.concatenate([rng.uniform(-4, 4, (1500, 3)), planar_voxels(rng, noise=0.0)])
    m = VoxelHashMap(voxel_size=1.0, min_point_distance=0.0, plane_tolerance=0.01, device=device)
    m.insert(torch.tensor(pts, device=device))
    T = se3_exp(np.array([0.05, -0.02, 0.03, 0.01, 0.02, -0.01]))
    source = torch.tensor(rng.uniform(-4, 16, (800, 3)), dtype=torch.float32, device=device)
    tau, kernel, surfel_range = 0.4, 0.1, 1.0
    H, g, chi2, pairs = m.icp_system(source, T, tau, kernel, surfel_range)
    x = source.double().cpu().numpy() @ T[:3, :3].T + T[:3, 3]
    near = m.nearest(torch.tensor(x, dtype=torch.float32, device=device))
    near = {k: v.double().cpu().numpy() for k, v in near._asdict().items()}
    plane_d = np.abs(np.sum(near["surfel_normal"] * (x - near["surfel_point"]), 1))
    plane = (near["surfel_distance"] <= surfel_range) & (near["surfel_distance"] <= near["distance"]) & (plane_d <= tau)
    point = ~plane & (near["distance"] <= tau)
    assert plane.sum() > 0 and point.sum() > 0 and pairs == plane.sum() + point.sum()
    use = plane | point
    tgt = np.where(plane[:, None], near["surfel_point"], near["point"])[use]
    normals = np.where(plane[:, None], near["surfel_normal"], 0.0)[use]
    as_t = lambda a: torch.tensor(a, device=device)  # noqa: E731
    Hr, gr, chi2r = icp_normal_equations(source[as_t(use)], as_t(tgt), T, kernel, as_t(normals))
    torch.testing.assert_close(H, Hr, rtol=1e-9, atol=1e-9 * float(Hr.abs().max()))
    torch.testing.assert_close(g, gr, rtol=1e-9, atol=1e-9 * float(gr.abs().max()))
    assert abs(float(chi2) - float(chi2r)) <= 1e-9 * float(chi2r)


@pytest.mark.parametrize("split", [False, True], ids=["in_thread", "split"])
@pytest.mark.parametrize("motion", ["converging", "jumps"])
def test_cached_icp_system_equals_uncached(device, motion, split):
    """A search cache carried across Gauss-Newton iterations never changes the system: equal to the uncached one
    at every step (it only skips searches it proves unchanged), with duplicates, surfels and empty voxels; and so
    do searches split over 27 threads a point (``split``, CUDA's default), against the uncached search in one
    thread on the same device."""
    rng = np.random.default_rng(17)
    pts = np.concatenate([rng.uniform(-4, 4, (1500, 3)), planar_voxels(rng, noise=0.0)])
    pts = np.concatenate([pts, pts[:200]])  # duplicate points: ties
    m = VoxelHashMap(voxel_size=1.0, min_point_distance=0.0, plane_tolerance=0.01, device=device)
    m.insert(torch.tensor(pts, device=device))
    source = torch.tensor(np.concatenate([rng.uniform(-4, 16, (800, 3)), pts[:300]]), dtype=torch.float32,
                          device=device)
    from kdd_warp.structures.voxel_map import ScanInputs

    assert_steps_match_uncached(m, source, ScanInputs(device, split=split), motion, rng, 8)


def assert_steps_match_uncached(m: VoxelHashMap, source: torch.Tensor, inputs, motion: str, rng, steps: int) -> None:
    """``inputs`` (a :class:`ScanInputs`, loaded with ``source`` once: a cache carries over the steps) gives, at each
    step's transform (``"converging"`` or ``"jumps"``), the pairs of a fresh uncached in-thread system of the same
    source, and its sums to 1e-12."""
    from kdd_warp.structures.gauss_newton import DeviceGaussNewton
    from kdd_warp.structures.voxel_map import ScanInputs

    runs = [(DeviceGaussNewton(m.device), inputs), (DeviceGaussNewton(m.device), ScanInputs(m.device, cached=False,
                                                                                             split=False))]
    launches = []
    for gn, loaded in runs:
        loaded.load(source, 0.9, 0.1, 1.0)
        launches.append(m.icp_launcher(loaded, gn).launch)
    for step in range(steps):
        if motion == "converging":
            xi = np.array([0.3, -0.2, 0.1, 0.02, 0.03, -0.02]) * 0.3**step
        else:
            xi = rng.normal(0, 0.4, 6) * np.array([1, 1, 1, 0.1, 0.1, 0.1])
        T = m.local_pose(se3_exp(xi))
        tested, fresh = (gn.evaluate(launch, T) for (gn, _), launch in zip(runs, launches, strict=True))
        assert tested[3] == fresh[3] > 0
        for a, b in zip(tested[:3], fresh[:3], strict=True):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12 * float(b.abs().max()))


def test_split_searches_equal_in_thread_ones_at_the_edges(device):
    """Split searches = in-thread ones on an empty map, for points beyond the keys' range, and after a larger
    source left its rows behind (a smaller one reuses the buffers: the rows past its count are not read)."""
    from kdd_warp.structures.gauss_newton import DeviceGaussNewton
    from kdd_warp.structures.voxel_map import KEY_REACH, ScanInputs

    rng = np.random.default_rng(5)
    m = VoxelHashMap(voxel_size=1.0, min_point_distance=0.0, plane_tolerance=0.01, device=device)
    pts = np.concatenate([rng.uniform(-4, 4, (1500, 3)), planar_voxels(rng, noise=0.0)])
    far = np.full((50, 3), 2.0 * KEY_REACH)  # beyond the keys' range: never matched
    runs = {split: (DeviceGaussNewton(device), ScanInputs(device, split=split)) for split in (False, True)}
    for case, source in (("empty map", pts[:400]), ("larger source", np.concatenate([pts[:900], far])),
                         ("smaller source", pts[100:400] + 0.1)):
        if case == "larger source":
            m.insert(torch.tensor(pts, device=device))
        systems = []
        for gn, inputs in runs.values():
            inputs.load(torch.tensor(source, dtype=torch.float32, device=device), 0.9, 0.1, 1.0)
            systems.append(gn.evaluate(m.icp_launcher(inputs, gn).launch, m.local_pose(np.eye(4))))
        (H, g, chi2, pairs), (Hs, gs, chi2s, pairs_s) = systems
        assert pairs_s == pairs and (pairs == 0) == (case == "empty map"), case
        for a, b in ((Hs, H), (gs, g), (chi2s, chi2)):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12 * float(b.abs().max()))


def test_split_searches_only_for_sources_up_to_their_limit(device):
    """A source of up to ``SPLIT_POINTS`` points splits its searches over a block a point; a larger one searches in
    the thread (a thread a point fills the GPU already)."""
    from kdd_warp.structures.voxel_map import SPLIT_POINTS, ScanInputs

    inputs = ScanInputs(device, split=True)
    inputs.load(torch.zeros((1000, 3), device=device), 0.5, 0.1, 1.0)
    assert inputs.split_searches
    inputs.load(torch.zeros((SPLIT_POINTS + 1, 3), device=device), 0.5, 0.1, 1.0)
    assert not inputs.split_searches
    assert not ScanInputs(device, split=False).split_searches


def test_source_loaded_from_device_rows_equals_a_host_load(device):
    """``ScanInputs.load_rows`` (rows and a count on the device, unread) gives the same systems as ``load``, cached
    or not, also after a larger source left rows behind; past the capacity only the first ``capacity`` rows load."""
    from kdd_warp.structures.gauss_newton import DeviceGaussNewton
    from kdd_warp.structures.voxel_map import ScanInputs

    rng = np.random.default_rng(8)
    pts = np.concatenate([rng.uniform(-4, 4, (1500, 3)), planar_voxels(rng, noise=0.0)])
    m = VoxelHashMap(voxel_size=1.0, min_point_distance=0.0, plane_tolerance=0.01, device=device)
    m.insert(torch.tensor(pts, device=device))
    buffer = torch.tensor(rng.uniform(-4, 6, (900, 3)), dtype=torch.float32, device=device)
    count = torch.zeros(1, dtype=torch.int32, device=device)
    rows, rows_count = _warp.to_warp(buffer, wp.vec3), _warp.to_warp(count)
    T = m.local_pose(se3_exp(np.array([0.2, -0.1, 0.05, 0.01, 0.02, -0.01])))
    runs = [(DeviceGaussNewton(device), ScanInputs(device, cached=cached)) for cached in (True, False) for _ in "ab"]
    for _, inputs in runs[1::2]:  # sized by a first load, as the odometry's first sweep sizes them
        inputs.load(buffer[100:900], 0.5, 0.2, 2.0)
    for n in (800, 300):
        count.fill_(n)
        systems = []
        for i, (gn, inputs) in enumerate(runs):
            if i % 2:
                inputs.load_rows(rows, rows_count, 0.9, 0.1, 1.0)
            else:
                inputs.load(buffer[:n], 0.9, 0.1, 1.0)
            systems.append(gn.evaluate(m.icp_launcher(inputs, gn).launch, T))
        for a, b in zip(systems[1::2], systems[::2], strict=True):
            assert a.pairs == b.pairs > 0
            for x, y in zip(a[:3], b[:3], strict=True):  # CUDA's float atomics add in any order
                torch.testing.assert_close(x, y, rtol=1e-12, atol=1e-12 * float(y.abs().max()))
    gn, inputs = runs[1]
    count.fill_(900)  # beyond the capacity (800): the first 800 rows
    inputs.load_rows(rows, rows_count, 0.9, 0.1, 1.0)
    assert inputs.capacity == 800 and int(inputs._count.item()) == 800
    torch.testing.assert_close(inputs._points, buffer[:800], rtol=0, atol=0)


def host_gauss_newton(system, T, max_iterations: int, tolerance: float):
    """The reference loop: ``T ← exp(−H⁻¹g)·T`` from ``system(T) = (H, g, χ², pairs)`` in numpy, stopping at
    ``‖ξ‖ < tolerance``; fewer than 6 pairs or ``λ_min ≤ 1e-10·λ_max`` stops it as degenerate (T unchanged)."""
    from kdd_warp.structures.gauss_newton import GaussNewtonResult

    pairs = 0
    for it in range(1, max_iterations + 1):
        H, g, _, pairs = system(T)
        H, g = H.cpu().numpy(), g.cpu().numpy()
        eig = np.linalg.eigvalsh(H) if pairs >= 6 else np.zeros(6)
        if pairs < 6 or not eig[-1] > 0 or eig[0] <= 1e-10 * eig[-1]:
            return GaussNewtonResult(T, it, False, True, pairs)
        xi = -np.linalg.solve(H, g)
        T = se3_exp(xi) @ T
        if np.linalg.norm(xi) < tolerance:
            return GaussNewtonResult(T, it, True, False, pairs)
    return GaussNewtonResult(T, max_iterations, False, False, pairs)


@pytest.mark.parametrize("case", ["converges", "exhausted", "degenerate", "no_pairs"])
def test_device_gauss_newton_equals_host_loop(device, case):
    """Solve and update on the device (DeviceGaussNewton) = the host loop (gauss_newton) on the same system:
    transform, iterations, flags and pairs."""
    from kdd_warp.structures.gauss_newton import DeviceGaussNewton
    from kdd_warp.structures.voxel_map import ScanInputs

    rng = np.random.default_rng(19)
    if case == "degenerate":  # one plane: point-to-plane pairs only constrain three of six directions
        xy = rng.uniform(-4, 4, (3000, 2))
        pts = np.concatenate([xy, np.full((3000, 1), 0.5)], 1)
    else:
        pts = np.concatenate([rng.uniform(-4, 4, (2000, 3)), planar_voxels(rng)])
    m = VoxelHashMap(voxel_size=1.0, min_point_distance=0.0, plane_tolerance=0.01, device=device)
    m.insert(torch.tensor(pts, device=device))
    T_true = se3_exp(np.array([0.08, -0.05, 0.03, 0.01, -0.02, 0.015]))
    source = torch.tensor((pts[::2] - T_true[:3, 3]) @ T_true[:3, :3], dtype=torch.float32, device=device)
    if case == "no_pairs":
        source = source + 100.0
    iterations = 3 if case == "exhausted" else 50
    args = (0.5, 0.2, 1.0)
    host = host_gauss_newton(lambda T: m.icp_system(source, T, *args), np.eye(4), iterations, 1e-8)
    gn, inputs = DeviceGaussNewton(device), ScanInputs(device)
    inputs.load(source, *args, support_radius=0.3)
    system = m.icp_launcher(inputs, gn)
    dev = gn.run(system.launch, np.eye(4), iterations, 1e-8, key=system.key)
    assert (dev.iterations, dev.converged, dev.degenerate, dev.pairs, dev.support) == (
        host.iterations, host.converged, host.degenerate, host.pairs, 0)
    counted = gn.run(system.launch, np.eye(4), iterations, 1e-8, key=system.key, support=system.support)
    assert (counted.iterations, counted.pairs) == (dev.iterations, dev.pairs)  # the support changes no step
    if device == "cpu":
        np.testing.assert_array_equal(counted.transform, dev.transform)
    else:  # CUDA's float64 atomics add in any order
        np.testing.assert_allclose(counted.transform, dev.transform, rtol=0, atol=1e-12)
    assert counted.support == m.support(source, m.world_pose(counted.transform), 0.3)  # at the run's end
    assert (counted.support > 0) == (case != "no_pairs")
    np.testing.assert_allclose(dev.transform, host.transform, atol=1e-9)
    assert dev.converged == (case == "converges") and dev.degenerate == (case in ("degenerate", "no_pairs"))
    if case == "converges":
        np.testing.assert_allclose(dev.transform, T_true, atol=1e-3)


def test_rank_check_is_the_eigenvalue_test(device):
    """The step's rank check (a shifted Cholesky factor, the Jacobi eigenvalues where it cannot decide) gives the
    Jacobi eigenvalue test's answer on every system, and numpy's float64 ``λ_min ≤ 1e-10·λ_max`` away from the
    threshold: PSD matrices of spectra from rank-deficient to well conditioned, ratios just around 1e-10, scales
    1e-6…1e6, and the near-degenerate plane's brute-force system."""
    rng = np.random.default_rng(41)
    ratios = [0.0, 1e-16, 1e-12, 5e-11, 9e-11, 1.1e-10, 2e-10, 3e-10, 1e-9, 1e-6, 1e-3, 0.5, 1.0]
    matrices, expected = [], []
    for ratio in ratios:
        for scale in (1e-6, 1.0, 1e6):
            Q, _ = np.linalg.qr(rng.normal(size=(6, 6)))
            spectrum = np.sort(np.r_[ratio, rng.uniform(ratio, 1.0, 4), 1.0]) * scale
            A = (Q * spectrum) @ Q.T
            A = (A + A.T) / 2
            eig = np.linalg.eigvalsh(A)
            far = not 0.5e-10 < eig[0] / eig[-1] < 2e-10
            matrices.append(A)
            expected.append(bool(eig[0] <= RANK_TOL * eig[-1]) if far else None)
    matrices += [np.zeros((6, 6)), np.diag([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])]
    expected += [True, True]
    A = torch.tensor(np.stack(matrices), dtype=torch.float64, device=device)
    out = torch.zeros((A.shape[0], 2), dtype=torch.int32, device=device)
    with _warp.scoped(A) as wdevice:
        wp.launch(_rank_checks, A.shape[0], device=wdevice,
                  inputs=[_warp.to_warp(A, wp.spatial_matrixd), wp.float64(RANK_TOL), _warp.to_warp(out)])
    answers = out.cpu().numpy()
    np.testing.assert_array_equal(answers[:, 0], answers[:, 1])  # the Jacobi test's answer on every system
    known = [i for i, e in enumerate(expected) if e is not None]
    assert len(known) > 30
    np.testing.assert_array_equal(answers[known, 0], np.array(expected)[known])


def test_replayed_gauss_newton_graph_equals_fresh_runs(device):
    """A run whose key matches replays the captured loop on the buffers' new contents (source, its size, the pair
    rule, the start): each replay equals a run captured afresh, and a larger source (new buffers) or a rebuilt table
    changes the key."""
    from kdd_warp.structures.gauss_newton import DeviceGaussNewton
    from kdd_warp.structures.voxel_map import ScanInputs

    rng = np.random.default_rng(23)
    pts = np.concatenate([rng.uniform(-4, 4, (2000, 3)), planar_voxels(rng)])
    m = VoxelHashMap(voxel_size=1.0, min_point_distance=0.0, plane_tolerance=0.01, device=device)
    m.insert(torch.tensor(pts, device=device))
    replaying, inputs = DeviceGaussNewton(device), ScanInputs(device)
    keys = []
    for step, (n, args) in enumerate([(900, (0.5, 0.2, 1.0)), (700, (0.3, 0.1, 0.5)), (900, (0.8, 0.3, 1.0)),
                                      (1200, (0.5, 0.2, 1.0))]):
        T_true = se3_exp(rng.normal(0, 0.04, 6))
        source = torch.tensor((pts[rng.choice(len(pts), n, replace=False)] - T_true[:3, 3]) @ T_true[:3, :3],
                              dtype=torch.float32, device=device)
        start = se3_exp(rng.normal(0, 0.01, 6))
        inputs.load(source, *args)
        system = m.icp_launcher(inputs, replaying)
        keys.append(system.key)
        replayed = replaying.run(system.launch, start, 30, 1e-8, key=system.key)
        fresh_gn, fresh_inputs = DeviceGaussNewton(device), ScanInputs(device)
        fresh_inputs.load(source, *args)
        fresh = fresh_gn.run(m.icp_launcher(fresh_inputs, fresh_gn).launch, start, 30, 1e-8)
        assert replayed.converged and fresh.converged and replayed.pairs > 100
        if str(device) == "cpu":  # one thread: the same sums bit for bit
            assert (replayed.iterations, replayed.pairs) == (fresh.iterations, fresh.pairs), step
            np.testing.assert_array_equal(replayed.transform, fresh.transform)
        else:  # CUDA's float64 atomics add in thread order
            np.testing.assert_allclose(replayed.transform, fresh.transform, atol=1e-7)
    assert keys[0] == keys[1] == keys[2] != keys[3]  # 1200 points outgrow the buffers
    m.recenter([3.0, 0.0, 0.0])
    assert m.icp_launcher(inputs, replaying).key != keys[3]


@pytest.mark.parametrize("max_iterations", [3, 13, 50])
def test_one_off_run_equals_the_captured_run(device, max_iterations):
    """A run without a key (``icp()``'s one-off runs) launches its iterations as it goes, reading the loop's flag
    every ``EAGER_STEPS``: the captured run's iterations, stop, pairs and support, and its transform (bit for bit on
    the CPU), whether the run converges or is cut at ``max_iterations`` (3 and 13 are no multiple of the steps
    between reads); and a capture runs with the cycle collector off (a collection freeing CUDA memory or a graph
    mid-capture aborts it), which it restores."""
    import gc

    from kdd_warp.structures.gauss_newton import DeviceGaussNewton
    from kdd_warp.structures.voxel_map import ScanInputs

    rng = np.random.default_rng(31)
    pts = np.concatenate([rng.uniform(-4, 4, (2000, 3)), planar_voxels(rng)])
    m = VoxelHashMap(voxel_size=1.0, min_point_distance=0.0, plane_tolerance=0.01, device=device)
    m.insert(torch.tensor(pts, device=device))
    T_true = se3_exp(np.array([0.2, -0.1, 0.05, 0.02, -0.03, 0.01]))
    source = torch.tensor((pts[::3] - T_true[:3, 3]) @ T_true[:3, :3], dtype=torch.float32, device=device)
    gn, inputs = DeviceGaussNewton(device), ScanInputs(device)
    inputs.load(source, 0.8, 0.3, 1.0, support_radius=0.5)
    system = m.icp_launcher(inputs, gn)
    seen = []
    capture = _warp.capture

    def watched(wdevice, body, modules=()):
        return capture(wdevice, lambda: (seen.append(gc.isenabled()), body()), modules)

    _warp.capture = watched
    try:
        captured = gn.run(system.launch, np.eye(4), max_iterations, 1e-10, key=system.key, support=system.support)
    finally:
        _warp.capture = capture
    assert seen == [False] and gc.isenabled()
    one_off = gn.run(system.launch, np.eye(4), max_iterations, 1e-10, support=system.support)
    assert (one_off.iterations, one_off.converged, one_off.degenerate, one_off.pairs, one_off.support) == (
        captured.iterations, captured.converged, captured.degenerate, captured.pairs, captured.support)
    assert captured.iterations <= max_iterations and captured.pairs > 100
    assert captured.converged == (captured.iterations < max_iterations)
    if device == "cpu":
        np.testing.assert_array_equal(one_off.transform, captured.transform)
    else:  # CUDA's float64 atomics add in any order
        np.testing.assert_allclose(one_off.transform, captured.transform, rtol=0, atol=1e-12)


def test_memory_and_export(tmp_path, device):
    rng = np.random.default_rng(8)
    pts = np.concatenate([rng.uniform(-4, 4, (500, 3)), planar_voxels(rng, noise=0.0) + [0, 10.0, 0]])
    m = VoxelHashMap(min_point_distance=0.0, plane_tolerance=0.01, device=device)
    m.insert(torch.tensor(pts, device=device))
    ref = ReferenceMap(1.0, 20, 0.0, 0.01)
    ref.insert(pts)
    voxels = len(ref.points) + len(ref.surfels)  # the documented float32-equivalent count, from the reference
    assert m.memory_bytes() == 12 * len(ref.all_points()) + 24 * len(ref.surfels) + 12 * voxels
    assert len(ref.surfels) == 6 and len(ref.all_points()) > 400
    path = tmp_path / "map.ply"
    write_map_ply(path, *(t.cpu().numpy() for t in (m.points(), *m.surfels())))
    raw = path.read_bytes()
    header, body = raw.split(b"end_header\n", 1)
    assert f"element vertex {m.num_points + m.num_surfels}".encode() in header
    rows = np.frombuffer(body, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"),
                                      ("nz", "<f4"), ("surfel", "u1")])
    xyz = np.stack([rows["x"], rows["y"], rows["z"]], 1)
    np.testing.assert_array_equal(sorted_rows(xyz[rows["surfel"] == 0]), sorted_rows(m.points().cpu().numpy()))
    assert (rows["surfel"] == 1).sum() == m.num_surfels == 6
    m.clear()
    assert m.empty and m.memory_bytes() == 0
    write_map_ply(path, *(t.cpu().numpy() for t in (m.points(), *m.surfels())))


def test_bad_input():
    m = VoxelHashMap()
    with pytest.raises(ValueError, match="points"):
        m.insert(torch.full((3, 3), float("nan")))
    with pytest.raises(ValueError, match="points"):
        m.insert(torch.zeros(3, 2))
    with pytest.raises(ValueError, match="uncertainty"):
        m.insert(torch.zeros(3, 3), torch.zeros(2))
    with pytest.raises(ValueError, match="voxel_size"):
        VoxelHashMap(voxel_size=0.0)
    with pytest.raises(ValueError, match="position"):
        m.remove_far([np.nan, 0, 0])
    for position, error in (([1.0, 2.0], ValueError), ("abc", TypeError), (None, TypeError), ([1, "x", 2], TypeError),
                            (np.zeros((1, 3)), ValueError), ([2e9, 0, 0], ValueError)):
        for call in (m.remove_far, m.recenter):
            with pytest.raises(error, match="position"):
                call(position)
    if torch.cuda.is_available():
        with pytest.raises(ValueError, match="queries"):
            m.nearest(torch.zeros(2, 3, device="cuda"))
    m.insert(torch.zeros(0, 3))
    assert m.empty and m.nearest(torch.zeros(0, 3)).distance.shape == (0,)


def test_surfels_need_min_points_and_spread(device):
    """Six coplanar points spread over a voxel make a surfel; six collinear ones (a single LiDAR ring) or five
    coplanar ones do not."""
    rng = np.random.default_rng(9)
    spread = np.column_stack([rng.uniform(0.1, 0.9, (6, 2)), np.full(6, 0.5)])
    line = np.column_stack([np.linspace(0.1, 0.9, 6), np.full(6, 0.5), np.full(6, 0.5)]) + [2.0, 0.0, 0.0]
    five = spread[:5] + [4.0, 0.0, 0.0]
    m = VoxelHashMap(min_point_distance=0.0, plane_tolerance=0.01, device=device)
    m.insert(torch.tensor(np.concatenate([spread, line, five]), device=device))
    sp, sn = (t.cpu().numpy() for t in m.surfels())
    assert m.num_surfels == 1 and m.num_points == 11 and np.floor(sp[0]).tolist() == [0.0, 0.0, 0.0]
    np.testing.assert_allclose(np.abs(sn[0]), [0.0, 0.0, 1.0], atol=1e-6)
    with pytest.raises(ValueError, match="surfel_min_points"):
        VoxelHashMap(surfel_min_points=2)


@pytest.mark.parametrize("n", [6, 12])
def test_surfel_spread_is_a_variance(device, n):
    """The spread test is on the points' middle principal variance (scatter / n) against ``(v / 10)²``, at every
    ``n``: ``n`` coplanar points along x in a voxel, pairs at ``y = ±a`` (variance ``a²``), make a surfel iff numpy's
    middle eigenvalue of their covariance is ``≥ 0.01`` — a = 0.08 does not (its scatter ``n·a²`` would pass
    an unscaled test), a = 0.12 does; also the cases just past the threshold at both n."""
    rows, expected = [], {}
    for k, a in enumerate([0.08, 0.12, 0.095, 0.105]):
        x = np.repeat(np.linspace(0.1, 0.9, n // 2), 2)  # each x at +a and -a: x and y uncorrelated
        pts = np.column_stack([x, 0.5 + a * (-1.0) ** np.arange(n), np.full(n, 0.5)])
        pts += [2.0 * k, 0.0, 0.0]
        rows.append(pts)
        expected[2 * k] = np.linalg.eigvalsh(np.cov(pts.T, bias=True))[1] >= 0.1**2
    assert [expected[2 * k] for k in range(4)] == [False, True, False, True]
    m = VoxelHashMap(voxel_size=1.0, min_point_distance=0.0, plane_tolerance=0.01, surfel_min_points=n,
                     device=device)
    m.insert(torch.tensor(np.concatenate(rows), device=device))
    surfel_voxels = {int(np.floor(p[0])) for p in m.surfels()[0].cpu().numpy()}
    assert surfel_voxels == {x for x, is_surfel in expected.items() if is_surfel}


def test_empty_map_takes_its_origin_from_far_points(device):
    """Georeferenced points (5e6 m) go into a new map, which moves its origin to them; a map that holds voxels
    keeps its origin and refuses points beyond its keys' range."""
    rng = np.random.default_rng(7)
    offset = np.array([5e5, 5e6, 30.0])
    pts = rng.uniform(-20, 20, (2000, 3)) + offset
    m = VoxelHashMap(voxel_size=1.0, max_points_per_voxel=5, max_range=100.0, device=device)
    m.insert(torch.tensor(pts, device=device))
    assert np.abs(m.origin - offset).max() <= 21.0 and (m.origin == np.round(m.origin)).all()
    ref = VoxelHashMap(voxel_size=1.0, max_points_per_voxel=5, max_range=100.0, device=device)
    ref.insert(torch.tensor(pts - m.origin, device=device))  # the same voxels, at the origin
    here, there = m.points().cpu().numpy() - m.origin, ref.points().cpu().numpy()
    np.testing.assert_allclose(sorted_rows(here), sorted_rows(there), atol=1e-5)
    with pytest.raises(ValueError, match="keys' range"):
        m.insert(torch.tensor(pts - offset, device=device))
