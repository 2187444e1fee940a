"""BatchOdometry against single KDDOdometry runs: the same poses and records (bitwise on the CPU) for drives of
different lengths that start late and skip steps, with and without timestamps, far from the origin; a NaN sweep is
flagged in its drive only, a drive that raises leaves the batch, bad input raises before any drive steps. The
batched stages (sweep pass, map integration, Gauss-Newton) against their single-drive counterparts."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch

from kdd_warp import BatchOdometry, KDDOdometry, OdometryConfig
from kdd_warp.datasets.synthetic import SyntheticScene, simulate_scan
from kdd_warp.se3 import se3_exp
from kdd_warp.structures.batch_gauss_newton import BatchGaussNewton
from kdd_warp.structures.batch_sweep import BatchPreprocessor
from kdd_warp.structures.batch_voxel_map import BatchScanInputs, VoxelMaps, stacked_rows
from kdd_warp.structures.gauss_newton import DeviceGaussNewton
from kdd_warp.structures.sweep import ScanPreprocessor
from kdd_warp.structures.voxel_map import ScanInputs, VoxelHashMap

ICP = OdometryConfig(mode="icp")
N_AZIMUTH = 360  # ~20 k points per sweep
FAR = np.array([5e6, -5e6, 120.0])


@functools.cache
def drive_sweeps(seed: int, n_frames: int) -> list:
    """A distorted synthetic drive (the simulator's frames, on the host)."""
    scene = SyntheticScene(seed=seed, n_frames=n_frames, speed=9.0 + seed, rate_hz=10.0)
    world = scene.trajectory.poses(scene.frame_time(np.arange(n_frames)))
    return [simulate_scan(scene, world[i], scene.sweep_poses(i, N_AZIMUTH), N_AZIMUTH, 0.01, seed=seed * 100 + i)
            for i in range(n_frames)]


def schedule(steps: int, frames: int, first: int = 0, skip: tuple[int, ...] = ()) -> list[int | None]:
    """Which frame a drive registers at each step (None: no sweep): from step ``first``, not at ``skip``."""
    out, i = [], 0
    for step in range(steps):
        if step < first or step in skip or i >= frames:
            out.append(None)
        else:
            out.append(i)
            i += 1
    return out


def sweep_of(frame, device: str, stamps: bool):
    points = torch.as_tensor(frame.points, device=device)
    return points, (torch.as_tensor(frame.timestamps, device=device) if stamps else None)


def run_both(device: str, config: OdometryConfig, drives: list[tuple[list, list[int | None], bool]],
             initial_poses=None, bad: dict[tuple[int, int], np.ndarray] | None = None):
    """The batch over ``drives`` (frames, schedule, with timestamps) and each drive's single run; ``bad[(k,
    step)]`` replaces that sweep (the single run registers an empty sweep instead, as the runner does)."""
    bad = bad or {}
    batch = BatchOdometry(config, len(drives), device=device, initial_poses=initial_poses)
    singles = [KDDOdometry(config, device, initial_pose=None if initial_poses is None else initial_poses[k])
               for k in range(len(drives))]
    steps = len(drives[0][1])
    for step in range(steps):
        points, stamps = [], []
        for k, (frames, plan, with_stamps) in enumerate(drives):
            i = plan[step]
            if i is None:
                points.append(None)
                stamps.append(None)
                continue
            p, s = sweep_of(frames[i], device, with_stamps)
            if (k, step) in bad:
                p, s = torch.as_tensor(bad[(k, step)], device=device), None
                singles[k].register_frame(np.zeros((0, 3), dtype=np.float32))
            else:
                singles[k].register_frame(p, s)
            points.append(p)
            stamps.append(s)
        poses = batch.register_frames(points, stamps)
        for k, pose in enumerate(poses):
            assert (pose is None) == (points[k] is None)
            if pose is not None:
                assert pose is batch.drives[k].poses[-1]
    return batch, singles


RECORD_FIELDS = ("index", "lost", "unexplained", "degenerate", "guess", "front_end", "doubt", "support",
                 "iterations", "inliers", "ransac_inliers", "sigma")


def assert_same_runs(batch: BatchOdometry, singles: list[KDDOdometry], exact: bool) -> None:
    for drive, single in zip(batch.drives, singles, strict=True):
        assert len(drive.poses) == len(single.poses)
        for a, b in zip(drive.poses, single.poses, strict=True):
            if exact:
                assert np.array_equal(a, b)
            else:
                np.testing.assert_allclose(a, b, atol=1e-4)
        for ra, rb in zip(drive.frames, single.frames, strict=True):
            for name in RECORD_FIELDS:
                if exact or name in ("index", "lost", "guess", "front_end"):
                    assert getattr(ra, name) == getattr(rb, name), name
        if exact:
            assert same_map(drive.map, single.map)


def rows(t: torch.Tensor) -> np.ndarray:
    """``t``'s rows in lexicographic order (a map lists its contents in table order, which its capacity sets)."""
    a = t.cpu().numpy()
    return a[np.lexsort(a.T[::-1])]


def same_map(a: VoxelHashMap, b: VoxelHashMap) -> bool:
    """The same origin, points and surfels."""
    sa, sb = a.surfels(), b.surfels()
    return (np.array_equal(a.origin, b.origin) and np.array_equal(rows(a.points()), rows(b.points()))
            and np.array_equal(rows(torch.cat([sa.points, sa.normals.double()], 1)),
                               rows(torch.cat([sb.points, sb.normals.double()], 1))))


def test_icp_batch_equals_single_runs(device):
    """Three drives: different lengths, one starting late, one skipping steps, one without timestamps."""
    drives = [(drive_sweeps(1, 7), schedule(9, 7), True),
              (drive_sweeps(2, 6), schedule(9, 6, skip=(2, 5)), True),
              (drive_sweeps(3, 5), schedule(9, 5, first=3), False)]
    batch, singles = run_both(device, ICP, drives)
    assert_same_runs(batch, singles, exact=device == "cpu")
    assert batch.errors == [None] * 3 and batch.bad_frames == [[], [], []]
    assert any(r.iterations and not r.lost for r in batch.drives[0].frames[4:])  # scan-to-map frames ran
    batch.reset()
    assert batch.poses == [[], [], []] and all(d.map.empty for d in batch.drives)


@pytest.mark.parametrize("config", [OdometryConfig(), OdometryConfig(mode="fpfh", front_end_schedule="always")],
                         ids=["default", "fpfh-always"])
def test_front_end_modes_equal_single_runs(device, config):
    """The default mode (TCKDD second opinions in doubt) and FPFH on every sweep: a sensor dropout in drive 0
    puts its registration in doubt, and the front-end's guess, registered per drive, is taken."""
    seq = drive_sweeps(1, 10)
    drives = [(seq[:4] + seq[7:], schedule(7, 7), True), (drive_sweeps(2, 6), schedule(7, 6, first=1), False)]
    batch, singles = run_both(device, config, drives)
    assert_same_runs(batch, singles, exact=device == "cpu")
    if batch.drives[0].schedule == "doubt":
        dropout = batch.drives[0].frames[4]
        assert dropout.doubt and "tckdd" in dropout.front_end
        if device == "cpu":  # taken here; on CUDA the better-supported of two close registrations may differ
            assert dropout.guess == "ransac"


def test_far_origin_drives(device):
    """Drives 5e6 m from the origin equal their single runs, and their motion that of a drive at the origin."""
    start = np.eye(4)
    start[:3, 3] = FAR
    drives = [(drive_sweeps(1, 6), schedule(6, 6), True), (drive_sweeps(2, 6), schedule(6, 6), True)]
    batch, singles = run_both(device, ICP, drives, initial_poses=[start, np.eye(4)])
    assert_same_runs(batch, singles, exact=device == "cpu")
    near, _ = run_both(device, ICP, drives[:1])
    for far_pose, near_pose in zip(batch.drives[0].poses, near.drives[0].poses, strict=True):
        moved = np.linalg.inv(start) @ far_pose
        np.testing.assert_allclose(moved[:3, :3], near_pose[:3, :3], atol=1e-4)
        np.testing.assert_allclose(moved[:3, 3], near_pose[:3, 3], atol=2e-2)


def test_nan_sweep_is_flagged_in_its_drive(device):
    frames = drive_sweeps(1, 6)
    nan = np.array(frames[3].points, dtype=np.float32)
    nan[::7] = np.nan
    drives = [(frames, schedule(6, 6), True), (drive_sweeps(2, 6), schedule(6, 6), True)]
    batch, singles = run_both(device, ICP, drives, bad={(0, 3): nan})
    assert_same_runs(batch, singles, exact=device == "cpu")
    assert batch.drives[0].frames[3].lost and not batch.drives[1].frames[3].lost
    assert len(batch.bad_frames[0]) == 1 and batch.bad_frames[0][0][0] == 3
    assert "NaN" in batch.bad_frames[0][0][1] and batch.bad_frames[1] == []
    assert batch.errors == [None, None]


def test_a_drive_that_raises_leaves_the_batch(device, monkeypatch):
    drives = [(drive_sweeps(1, 5), schedule(5, 5), True), (drive_sweeps(2, 5), schedule(5, 5), True)]
    batch = BatchOdometry(ICP, 2, device=device)
    single = KDDOdometry(ICP, device)
    for step in range(5):
        if step == 2:
            def broken(sweep):
                raise RuntimeError("the front-end broke")
            monkeypatch.setattr(batch.drives[0], "_guess", broken)
        sweeps = [sweep_of(frames[step], device, True) for frames, _, _ in drives]
        poses = batch.register_frames([s[0] for s in sweeps], [s[1] for s in sweeps])
        single.register_frame(*sweeps[1])
        assert (poses[0] is None) == (step >= 2)
        assert np.array_equal(poses[1], single.poses[-1]) or device != "cpu"
    assert batch.errors[0] == "RuntimeError: the front-end broke" and batch.errors[1] is None
    assert len(batch.drives[0].poses) == 2 and len(batch.drives[1].poses) == 5


def test_bad_input_raises_before_any_drive_steps(device):
    batch = BatchOdometry(ICP, 2, device=device)
    points = torch.zeros((100, 3), device=device)
    with pytest.raises(ValueError, match="points has 1 sweeps for 2 drives"):
        batch.register_frames([points])
    with pytest.raises(TypeError, match="points must be a list"):
        batch.register_frames(points)
    with pytest.raises(ValueError, match=r"points\[1\] must have shape"):
        batch.register_frames([points, torch.zeros((10, 2), device=device)])
    with pytest.raises(TypeError, match=r"points\[0\] must hold float32"):
        batch.register_frames([np.zeros((10, 3), dtype=np.int32), None])
    with pytest.raises(ValueError, match=r"points\[1\] is on meta"):
        batch.register_frames([points, torch.zeros((10, 3), device="meta")])
    with pytest.raises(ValueError, match=r"timestamps\[0\] has 3 rows"):
        batch.register_frames([points, None], [torch.zeros(3, device=device), None])
    with pytest.raises(ValueError, match=r"timestamps\[1\] is given but points\[1\] is None"):
        batch.register_frames([points, None], [None, torch.zeros(3, device=device)])
    with pytest.raises(ValueError, match="timestamps has 1 entries"):
        batch.register_frames([points, None], [None])
    assert batch.poses == [[], []]
    with pytest.raises(ValueError, match="n_drives"):
        BatchOdometry(ICP, 0, device=device)
    with pytest.raises(ValueError, match="initial_poses has 1 poses for 2 drives"):
        BatchOdometry(ICP, 2, device=device, initial_poses=[np.eye(4)])
    with pytest.raises(ValueError, match="saliency gate"):
        BatchOdometry(OdometryConfig(mode="tckdd", point_max_uncertainty=0.5), 2, device=device)
    assert batch.register_frames([None, None]) == [None, None]
    pose, none = batch.register_frames([np.zeros((0, 3), dtype=np.float32), None])
    assert none is None and batch.drives[0].frames[-1].lost and np.array_equal(pose, np.eye(4))


def random_sweeps(rng: np.random.Generator, device: str) -> tuple[list, list, list]:
    """Sweeps of mixed sizes (one empty, one all beyond the crop, float64 and float32), some with timestamps."""
    sizes = [3000, 0, 500, 4000, 200]
    points, stamps, motions = [], [], []
    for k, n in enumerate(sizes):
        p = rng.uniform(-60, 60, (n, 3)) * (10.0 if k == 4 else 1.0)
        points.append(torch.as_tensor(p if k % 2 else p.astype(np.float32), device=device))
        stamps.append(torch.as_tensor(rng.uniform(0, 1, n), device=device) if k in (0, 3) else None)
        xi = rng.normal(size=6) * [0.5, 0.5, 0.05, 0.01, 0.01, 0.05]
        motions.append(se3_exp(xi))
    return points, stamps, motions


def test_batched_sweep_pass_equals_the_single_pass(device):
    rng = np.random.default_rng(5)
    single = ScanPreprocessor(2.0, 100.0, 0.5, 1.5, torch.device(device))
    batch = BatchPreprocessor(single)
    for _ in range(2):  # buffers reused
        points, stamps, motions = random_sweeps(rng, device)
        for got, p, s, m in zip(batch(points, stamps, motions), points, stamps, motions, strict=True):
            want = single(p, s, m)
            for a, b in zip(got, want, strict=True):
                assert torch.equal(a, b)
    assert all(c.scan.shape == (0, 3) for c in batch([points[1]], [None], [np.eye(4)]))


def test_batched_map_integration_equals_single_maps(device):
    """Maps of three drives (one far from the origin, one recentring, one growing its table) integrated together
    hold what each map integrated alone holds."""
    rng = np.random.default_rng(7)
    kwargs = dict(voxel_size=1.0, max_points_per_voxel=8, max_range=60.0, device=device, initial_capacity=16)
    batched = [VoxelHashMap(**kwargs) for _ in range(3)]
    alone = [VoxelHashMap(**kwargs) for _ in range(3)]
    maps = VoxelMaps(batched)
    offsets = [np.zeros(3), FAR, np.zeros(3)]
    for step in range(4):
        clouds, poses = [], []
        for k in range(3):
            plane = np.c_[rng.uniform(-12, 12, (3000, 2)), rng.normal(0.5, 0.01, 3000)]
            clouds.append(torch.as_tensor(np.r_[plane, rng.uniform(-40, 40, (500, 3))], dtype=torch.float32,
                                          device=device))
            pose = np.eye(4)
            pose[:3, 3] = offsets[k] + [step * (70.0 if k == 2 else 3.0), 0, 0]
            poses.append(pose)
            alone[k].integrate(clouds[k], pose)
        assert maps.integrate([0, 1, 2], torch.cat(clouds), [c.shape[0] for c in clouds], poses) == {}
    for a, b in zip(batched, alone, strict=True):
        assert same_map(a, b)
        assert a.num_voxels == b.num_voxels and a.num_surfels > 0
    assert [tuple(s) for s in maps.stats([2, 0])] == [(alone[2].num_voxels, batched[2]._t["used"].item()),
                                                      (alone[0].num_voxels, batched[0]._t["used"].item())]


def test_a_map_that_fails_to_recentre_is_left_out(device, monkeypatch):
    """A drive whose recentring raises is left out of the integration, with its error; the others are
    integrated."""
    rng = np.random.default_rng(3)
    batched = [VoxelHashMap(voxel_size=1.0, max_range=60.0, device=device) for _ in range(3)]
    alone = [VoxelHashMap(voxel_size=1.0, max_range=60.0, device=device) for _ in range(3)]
    clouds = [torch.as_tensor(rng.uniform(-20, 20, (500 + 100 * k, 3)), dtype=torch.float32, device=device)
              for k in range(3)]
    poses = [np.eye(4) for _ in range(3)]
    poses[1][:3, 3] = [500.0, 0, 0]  # drive 1 must recentre

    def refuse(position):
        raise ValueError("no room")

    monkeypatch.setattr(batched[1], "recenter", refuse)
    failed = VoxelMaps(batched).integrate([2, 1, 0], torch.cat(clouds[::-1]), [c.shape[0] for c in clouds[::-1]],
                                          poses[::-1])
    assert list(failed) == [1] and str(failed[1]) == "no room"
    for k in (0, 2):
        alone[k].integrate(clouds[k], poses[k])
        assert same_map(batched[k], alone[k])
    assert batched[1].empty


def test_batched_gauss_newton_equals_single_runs(device):
    """Scan-to-map runs of three drives on their maps, with their support counts, equal the single runs (bitwise on
    the CPU); the captured runs replayed on new sources and starts, and on a subset of the drives in another order,
    equal fresh single runs too."""
    rng = np.random.default_rng(11)
    maps = [VoxelHashMap(voxel_size=1.0, max_range=60.0, device=device) for _ in range(3)]
    boxes = []
    for k, m in enumerate(maps):
        ground = np.c_[rng.uniform(-30, 30, (3000, 2)), rng.normal(0, 0.01, 3000)]
        walls = np.c_[rng.uniform(-30, 30, 2000), np.full(2000, 12.0 + k), rng.uniform(0, 5, 2000)]
        boxes.append(np.r_[ground, walls, walls[:, [1, 0, 2]]])
        m.integrate(torch.as_tensor(boxes[k], dtype=torch.float32, device=device), np.eye(4))
    rules = [(1.5, 0.5), (1.0, 0.3), (1.0, 0.3)]
    gn, batch = BatchGaussNewton(3, device), VoxelMaps(maps)
    inputs = BatchScanInputs(3, torch.device(device))
    keys = []
    for step, drives in enumerate([[0, 1, 2], [0, 1, 2], [2, 0]]):
        sources, inits = [], []
        for k in drives:
            box = boxes[k][step::3]
            sources.append(torch.as_tensor(box + rng.normal(0, 0.02, box.shape), dtype=torch.float32, device=device))
            init = np.eye(4)
            init[:3, 3] = [0.3, -0.2 + 0.1 * step, 0.05 * k]
            inits.append(init)
        if step == 2:
            sources[0] = sources[0][:0]  # drive 2 has no source: degenerate
        inputs.load(sources, [rules[k][0] for k in drives], [rules[k][1] for k in drives], 1.0, 0.5)
        system = batch.icp_launcher(drives, inputs, gn)
        keys.append(system.key)
        runs = gn.run(system.launch, drives, inits, 30, 1e-4, key=system.key, support=system.support)
        for j, k in enumerate(drives):
            single, single_inputs = DeviceGaussNewton(device), ScanInputs(device)
            single_inputs.load(sources[j], *rules[k], 1.0, 0.5)
            launch = maps[k].icp_launcher(single_inputs, single)
            want = single.run(launch.launch, inits[j], 30, 1e-4, support=launch.support)
            got = runs[j]
            assert (got.iterations, got.converged, got.degenerate) == (want.iterations, want.converged,
                                                                       want.degenerate)
            if device == "cpu":
                assert np.array_equal(got.transform, want.transform)
                assert (got.pairs, got.support) == (want.pairs, want.support)
            else:
                np.testing.assert_allclose(got.transform, want.transform, atol=1e-6)
                assert abs(got.support - want.support) <= 0.01 * want.support + 2
        assert runs[-1].converged and runs[-1].support == maps[drives[-1]].support(
            sources[-1], runs[-1].transform, 0.5) > 0
    assert runs[0].degenerate and runs[0].support == 0
    assert keys[0] == keys[1] != keys[2]  # the same buffers: replayed; another subset: its own graph


@pytest.mark.parametrize("counts", [[3, 0, 5, 1], [0, 0, 4], [7], [0], [2, 0, 0]])
def test_stacked_rows(device, counts):
    """Each stacked row's drive (drives without rows included) and the first rows, against a loop."""
    drive, starts = stacked_rows(counts, torch.device(device))
    want = [k for k, n in enumerate(counts) for _ in range(n)]
    assert drive.dtype == starts.dtype == torch.int32 and drive.device.type == torch.device(device).type
    assert drive.tolist() == want and starts.tolist() == [sum(counts[:k]) for k in range(len(counts) + 1)]
