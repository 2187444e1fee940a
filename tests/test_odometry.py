"""KDDOdometry on short synthetic sequences at 10 m/s from a standing start (no motion prior): drift bounds,
deskew against the simulator's per-column poses, KISS-ICP on the same sequence, the front-ends (FPFH, TCKDD) and
their validation, robustness to bad frames, config YAML."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import torch

from kdd_warp.datasets.synthetic import SyntheticScene, simulate_scan
from kdd_warp.models.tckdd import shipped_weights
from kdd_warp.odometry.config import OdometryConfig
from kdd_warp.odometry.pipeline import KDDOdometry
from kdd_warp.se3 import rotation_angle, se3_exp
from kdd_warp.summary import FrontEndSummary

N_FRAMES = 8
SPEED = 10.0  # m/s at 10 Hz: about 1 m per sweep, the first step without any motion prior
N_AZIMUTH = 1000  # ~62 k points per sweep


@functools.cache
def sequence(distorted: bool, n_azimuth: int = N_AZIMUTH, device: str = "cpu"):
    """Frames (ray-cast on ``device``), ground-truth poses relative to frame 0, and per-frame column poses (world,
    for deskew checks)."""
    scene = SyntheticScene(seed=1, n_frames=N_FRAMES, speed=SPEED, rate_hz=10.0)
    world = scene.trajectory.poses(scene.frame_time(np.arange(N_FRAMES)))
    columns = [scene.sweep_poses(i, n_azimuth) for i in range(N_FRAMES)]
    frames = [simulate_scan(scene, world[i], columns[i] if distorted else None, n_azimuth, 0.01, seed=i,
                            device=device) for i in range(N_FRAMES)]
    return frames, np.linalg.inv(world[0]) @ world, world, columns


def drift(poses, gt, first: int = 0):
    """Translation (m) and rotation (deg) error of the motion from frame ``first`` to the last frame."""
    E = np.linalg.inv(np.linalg.inv(gt[first]) @ gt[-1]) @ (np.linalg.inv(poses[first]) @ poses[-1])
    return float(np.linalg.norm(E[:3, 3])), float(np.rad2deg(rotation_angle(E[:3, :3])))


ICP = OdometryConfig(mode="icp")  # the tests' default front-end, whatever weights the package ships


def every_sweep(mode: str = "fpfh", **kwargs) -> OdometryConfig:
    """A config whose front-end runs on every sweep (the guess-validation tests)."""
    return OdometryConfig(mode=mode, front_end_schedule="always", **kwargs)


class StubFrontEnd:
    """A front-end that reports ``motion`` (``T_previous_current`` or None) for every sweep."""

    name = "stub"

    def __init__(self, motion, inliers: int = 100):
        self.result, self.calls = (motion, inliers), 0

    def observe(self, clouds):
        pass

    replace = observe

    def motion(self):
        self.calls += 1
        return self.result


def use_front_end(odo: KDDOdometry, front_end) -> None:
    odo.policy.front_end = odo.policy.first_front_end = front_end


def run(frames, config=ICP, device="cpu", stamps=True, n=N_FRAMES):
    odo = KDDOdometry(config, device=device)
    for f in frames[:n]:
        odo.register_frame(torch.tensor(f.points, device=device),
                           torch.tensor(f.timestamps, device=device) if stamps else None)
    return odo


# Measured on the CPU (issue 19), undistorted / distorted with deskew: drift from frame 0 0.040 / 0.019 m, 0.082 /
# 0.074 deg; from frame 1 0.031 / 0.017 m; worst step 0.025 / 0.043 m. The bounds are 1.5x to 3x that. Planted bugs
# break them: no deskew 0.46 m (distorted), a frozen motion model 0.070 / 0.46 m, no scan-to-scan bootstrap 0.098 /
# 1.25 m (and a lost first step alone costs ~0.9 m).
DRIFT_BOUNDS = {False: (0.06, 0.045, 0.07), True: (0.06, 0.05, 0.13)}  # from frame 0, from frame 1, worst step (m)


@pytest.mark.parametrize("distorted", [False, True])
def test_drift_at_10_m_s_from_standing_start(device, distorted):
    frames, gt, _, _ = sequence(distorted, device=device)
    odo = run(frames, device=device, stamps=distorted)
    assert all(p.shape == (4, 4) and p.dtype == np.float64 for p in odo.poses)
    np.testing.assert_array_equal(odo.poses[0], np.eye(4))
    assert np.linalg.norm(gt[-1][:3, 3]) > 6.0
    from_0, from_1, step = DRIFT_BOUNDS[distorted]
    trans, rot = drift(odo.poses, gt)
    assert trans < from_0 and rot < 0.25, (trans, rot)
    trans1, rot1 = drift(odo.poses, gt, first=1)  # the first step is the hardest: a single-sweep map
    assert trans1 < from_1 and rot1 < 0.25, (trans1, rot1)
    steps = [np.linalg.norm((np.linalg.inv(gt[i]) @ gt[i + 1])[:3, 3]
                            - (np.linalg.inv(odo.poses[i]) @ odo.poses[i + 1])[:3, 3]) for i in range(N_FRAMES - 1)]
    assert max(steps) < step, steps  # every step, the first (0.87 m, no motion prior) included
    assert not any(r.lost for r in odo.frames)
    first = odo.frames[0]  # an empty map: the start stands, no registration recorded
    assert (first.iterations, first.inliers, first.degenerate, first.support) == (0, 0, False, 0.0)
    assert odo.frames[-1].inliers > 100 and odo.frames[-1].keypoints.shape[0] > 100
    assert odo.frames[0].scan is None and odo.frames[-1].scan is not None  # only the latest frame keeps clouds
    assert odo.map.num_voxels > 0 and odo.map.num_surfels > 0


def test_queued_registration_changes_nothing():
    """The scan-to-map run that a sweep surely starts from the prediction, launched before the sweep's sizes are
    read, gives exactly the poses and records of the run made after them, also after a sweep refused for a NaN once
    its run was queued; it is taken on most sweeps, and a sweep whose registration points outgrow the loaded buffers
    (frame 0's first) is registered again from a host load."""
    frames, _, _, _ = sequence(True)
    queued, plain = KDDOdometry(ICP), KDDOdometry(ICP)
    plain._queued_scan_to_map = lambda sweep: None
    host_loads, load = [], queued._scan.load
    queued._scan.load = lambda *args: host_loads.append(len(queued.poses)) or load(*args)
    bad = frames[-1].points.copy()
    bad[7] = np.nan  # refused after the queued run was launched: it leaves nothing behind
    for f in [*frames, None, frames[-1]]:
        for odo in (queued, plain):
            if f is None:
                with pytest.raises(ValueError, match="NaN"):
                    odo.register_frame(bad, frames[-1].timestamps)
            else:
                odo.register_frame(f.points, f.timestamps)
    np.testing.assert_array_equal(np.stack(queued.poses), np.stack(plain.poses))
    fields = ("iterations", "inliers", "support", "sigma", "degenerate", "lost")
    assert [[getattr(r, k) for k in fields] for r in queued.frames] == [[getattr(r, k) for k in fields]
                                                                        for r in plain.frames]
    scan_to_map = [i for i, r in enumerate(queued.frames) if i == 0 or i > queued.config.bootstrap.bootstrap_frames]
    assert 0 in host_loads and len(host_loads) <= len(scan_to_map) // 2, (host_loads, scan_to_map)


def test_deskew_moves_points_to_end_of_sweep():
    """Each deskewed scan, placed at its ground-truth end-of-sweep pose, matches where the simulator's per-column
    poses put the points (the raw scan is off by the sweep's motion, ~1 m), and so does the last scan placed at
    the estimated pose; without timestamps the registered scan stays ~0.45 m off. (On these smooth drives the
    distortion is nearly the same every sweep, so it barely changes relative drift: both runs meet the drift
    bounds above; deskew fixes the geometry of the scans and the map.)"""
    frames, _, world, columns = sequence(True)
    errors = {}
    for stamps in (True, False):
        odo = KDDOdometry(ICP)
        for i, f in enumerate(frames):
            odo.register_frame(f.points, f.timestamps if stamps else None)
            keep = np.linalg.norm(f.points, axis=1) <= odo.config.preprocessing.max_range
            C = columns[i][np.round(f.timestamps[keep] * N_AZIMUTH).astype(int) - 1]
            truth = np.einsum("nij,nj->ni", C[:, :3, :3], f.points[keep]) + C[:, :3, 3]
            scan = odo.frames[-1].scan.double().numpy()
            assert scan.shape == truth.shape
            for name, T in (("end", world[i]), ("estimated", world[0] @ odo.poses[-1])):
                errors[stamps, name, i] = np.linalg.norm(scan @ T[:3, :3].T + T[:3, 3] - truth, axis=1).mean()
    assert errors[True, "end", 0] > 0.3  # sweep 0 has no motion estimate yet
    assert all(errors[True, "end", i] < 0.02 for i in range(1, N_FRAMES)), errors
    assert errors[True, "estimated", N_FRAMES - 1] < 0.05 and errors[False, "estimated", N_FRAMES - 1] > 0.3


@pytest.mark.parametrize("distorted", [False, True])
def test_drift_not_worse_than_kiss_icp(distorted):
    """Same sequence, KISS-ICP with its own best deskew setting; measured from frame 1 (KISS-ICP loses the first
    step at this speed, which would make the comparison trivial)."""
    kiss_icp = pytest.importorskip("kiss_icp.kiss_icp")
    from kiss_icp.config import load_config

    frames, gt, _, _ = sequence(distorted)
    kiss_errors = []
    for deskew in ([False, True] if distorted else [False]):
        cfg = load_config(None)
        cfg.data.deskew = deskew
        kiss = kiss_icp.KissICP(cfg)
        poses = []
        for f in frames:
            kiss.register_frame(f.points.astype(np.float64), f.timestamps.astype(np.float64) if deskew else np.zeros(0))
            poses.append(kiss.last_pose.copy())
        kiss_errors.append(drift(poses, gt, first=1)[0])
    ours = drift(run(frames, stamps=distorted).poses, gt, first=1)[0]
    assert ours <= min(kiss_errors), (ours, kiss_errors)


def test_fpfh_front_end_tracks_and_estimates_motion():
    frames, gt, _, _ = sequence(False)
    odo = run(frames, every_sweep(), stamps=False, n=4)
    trans, rot = drift(odo.poses, gt[:4])
    assert trans < 0.05 and rot < 0.3, (trans, rot)
    assert all(r.ransac_inliers >= odo.config.front_end.ransac_min_inliers for r in odo.frames[1:])
    assert odo.frames[1].guess == "ransac"  # no motion prior yet: the front-end's guess wins
    assert {r.guess for r in odo.frames} <= {"constant_velocity", "ransac"}
    fe = odo.policy.front_end  # its raw scan-to-scan motion is within the ICP basin
    fe.reset()
    fe.observe(odo.preprocess(torch.tensor(frames[2].points), None, np.eye(4)))
    fe.observe(odo.preprocess(torch.tensor(frames[3].points), None, np.eye(4)))
    motion, inliers = fe.motion()
    true = np.linalg.inv(gt[2]) @ gt[3]
    assert inliers >= 20 and np.linalg.norm(motion[:3, 3] - true[:3, 3]) < 0.5


def test_wrong_front_end_guess_is_rejected():
    """A front-end that reports a motion 3 m off is outvoted by the map; a correct one is taken."""
    frames, gt, _, _ = sequence(False)
    odo = KDDOdometry(every_sweep())
    for f in frames[:3]:
        odo.register_frame(f.points)
    wrong = se3_exp(np.array([0.0, 3.0, 0.0, 0.0, 0.0, 0.2])) @ (np.linalg.inv(gt[2]) @ gt[3])
    use_front_end(odo, StubFrontEnd(wrong))
    odo.register_frame(frames[3].points)
    assert odo.frames[-1].guess == "constant_velocity"
    assert drift(odo.poses, gt[:4])[0] < 0.05
    right = np.linalg.inv(gt[3]) @ gt[4]
    odo.motion.delta = np.eye(4)  # a stale motion model: now the front-end must win
    use_front_end(odo, StubFrontEnd(right))
    odo.register_frame(frames[4].points)
    assert odo.frames[-1].guess == "ransac" and drift(odo.poses, gt[:5])[0] < 0.05


def test_taken_guess_deskews_the_sweep_again():
    """A sweep whose front-end guess replaces a stale prediction is deskewed with the guessed motion, not the
    stale one, and registers as well as with a right motion model."""
    frames, gt, _, _ = sequence(True)
    odo = run(frames, every_sweep(), n=4)
    right = np.linalg.inv(gt[3]) @ gt[4]
    odo.motion.delta = np.eye(4)  # stale: the sweep would be deskewed (and predicted) as standing still
    use_front_end(odo, StubFrontEnd(right))
    points, stamps = torch.tensor(frames[4].points), torch.tensor(frames[4].timestamps)
    odo.register_frame(points, stamps)
    assert odo.frames[-1].guess == "ransac"
    torch.testing.assert_close(odo.frames[-1].scan, odo.preprocess(points, stamps, right).scan)
    assert not torch.allclose(odo.frames[-1].scan, odo.preprocess(points, stamps, np.eye(4)).scan)
    assert drift(odo.poses, gt[:5])[0] < 0.05


def test_lone_correction_is_a_jump_two_are_a_new_speed():
    """After a dropout (sweep 4 lost) the front-end's correction moves the pose and the motion model stays, so the
    next sweep is predicted right without the front-end; two corrections in a row (a stale model, twice) set the
    model to their motion. (The rule itself: test_motion.py.)"""
    frames, gt, _, _ = sequence(False)
    odo = run(frames, every_sweep(), stamps=False, n=4)
    speed = odo.motion.delta.copy()
    use_front_end(odo, StubFrontEnd(np.linalg.inv(gt[3]) @ gt[5]))
    odo.register_frame(frames[5].points)
    assert odo.frames[-1].guess == "ransac" and np.array_equal(odo.motion.delta, speed)
    use_front_end(odo, StubFrontEnd(None, 0))
    odo.register_frame(frames[6].points)
    E = np.linalg.inv(gt[6]) @ odo.poses[-1]
    assert odo.frames[-1].guess == "constant_velocity" and np.linalg.norm(E[:3, 3]) < 0.05

    odo = run(frames, every_sweep(), stamps=False, n=4)
    for i, kept in ((4, True), (5, False)):
        odo.motion.delta = np.eye(4)  # stale: the front-end's right motion wins
        use_front_end(odo, StubFrontEnd(np.linalg.inv(gt[i - 1]) @ gt[i]))
        odo.register_frame(frames[i].points)
        assert odo.frames[-1].guess == "ransac"
        assert np.array_equal(odo.motion.delta, np.eye(4)) == kept
    np.testing.assert_allclose(odo.motion.delta, np.linalg.inv(odo.poses[-2]) @ odo.poses[-1])
    assert np.linalg.norm(odo.motion.delta[:3, 3] - (np.linalg.inv(gt[4]) @ gt[5])[:3, 3]) < 0.05


def test_front_end_runs_only_when_the_prediction_is_in_doubt():
    """Default schedule: on a smooth drive the front-end never runs after frame 1 (the doubt rule itself, with
    constructed supports: test_guess.py; a sweep in doubt: the 46 m jump below)."""
    frames, _, _, _ = sequence(False)
    odo = run(frames, OdometryConfig(mode="fpfh"), stamps=False, n=5)
    assert odo.schedule == "doubt" and odo.frames[1].front_end == "fpfh"
    assert all(r.front_end == "" and not r.doubt and not r.unexplained for r in odo.frames[2:])
    assert all(0.5 < r.support <= 1.0 for r in odo.frames[1:])


def test_a_large_icp_correction_puts_the_prediction_in_doubt():
    """A prediction ICP has to move more than doubt_correction (0.5 m) is in doubt even when the support is fine."""
    frames, gt, _, _ = sequence(False)
    odo = run(frames, OdometryConfig(mode="fpfh"), stamps=False, n=5)
    stub = StubFrontEnd(None, 0)
    use_front_end(odo, stub)
    for k, (offset, doubt) in enumerate(((0.3, False), (0.7, True)), start=5):
        odo.motion.delta = se3_exp(np.array([offset, 0.0, 0.0, 0.0, 0.0, 0.0])) @ odo.motion.delta
        odo.register_frame(frames[k].points)
        assert odo.frames[-1].doubt == doubt and (stub.calls > 0) == doubt, offset
        assert np.linalg.norm(odo.poses[-1][:3, 3] - gt[k][:3, 3]) < 0.05  # ICP recovers either way


def _jump_frames():
    """Frames 0-9 and 60-61 of a 9 m/s drive: 46 m between the 10th and the 11th sweep."""
    scene = SyntheticScene(seed=1, n_frames=62, speed=9.0, rate_hz=10.0)
    world = scene.trajectory.poses(scene.frame_time(np.arange(62)))
    kept = list(range(10)) + [60, 61]
    frames = [simulate_scan(scene, world[i], None, 600, 0.01, seed=i) for i in kept]
    return frames, np.stack([np.linalg.inv(world[0]) @ world[i] for i in kept])


def test_a_45_m_jump_is_never_silent():
    """A 46 m jump the prediction cannot explain: without a front-end that registers it (icp and fpfh modes) the
    sweep is flagged unexplained and leaves the map and the motion model alone; so does the next one, whose support
    (0.405 × the sweeps' before, above jump_support_ratio 0.5 × the median 0.788) stays below doubt_support_ratio ×
    it. In fpfh mode both are in doubt and the front-end runs on them. The default front-end either registers the
    jump (the pose within 0.5 m) or flags it."""
    frames, gt = _jump_frames()
    assert np.linalg.norm(gt[10][:3, 3] - gt[9][:3, 3]) > 45
    for config in (ICP, OdometryConfig(mode="fpfh")):
        odo = run(frames, config, stamps=False, n=10)
        size = (odo.map.num_points, odo.map.num_surfels, odo.map.num_voxels)
        speed = odo.motion.delta.copy()
        for k in (10, 11):  # the sweep after the jump too: mapping resumes only with a sweep the map clearly supports
            odo.register_frame(frames[k].points)
            assert odo.frames[-1].unexplained and (odo.map.num_points, odo.map.num_surfels, odo.map.num_voxels) == size
            assert np.array_equal(odo.motion.delta, speed)
        median = float(np.median([r.support for r in odo.frames[5:10]]))
        assert 0.5 * median < odo.frames[11].support < 0.8 * median  # flagged by the hysteresis alone
        if config.front_end.mode == "fpfh":
            assert odo.front_end_summary() == FrontEndSummary("fpfh", "doubt", {"fpfh": 3}, guesses_taken=1,
                                                              doubts=2, unexplained=[10, 11], lost=[])
    if not shipped_weights("kitti").is_file():
        pytest.skip("no shipped TCKDD weights")
    odo = run(frames, OdometryConfig(), stamps=False, n=12)
    assert odo.mode == "tckdd"
    for k in (10, 11):
        record, error = odo.frames[k], np.linalg.norm(odo.poses[k][:3, 3] - gt[k][:3, 3])
        assert record.unexplained or error < 0.5, (k, error, record)
    assert odo.frames[10].doubt and "tckdd" in odo.frames[10].front_end


def test_tckdd_mode_runs_with_a_checkpoint(tmp_path):
    from kdd_warp.models.tckdd import TCKDD

    path = tmp_path / "tiny.pt"
    TCKDD(width=0.0625, seed=3).save(path)
    with pytest.raises(ValueError, match="checkpoint"):
        KDDOdometry(OdometryConfig(mode="tckdd", model_path=str(tmp_path / "missing.pt")))
    assert OdometryConfig(mode="tckdd").front_end.weights_path.endswith(".pt")  # the shipped weights by default
    frames, gt, _, _ = sequence(False, n_azimuth=300)
    config = every_sweep("tckdd", model_path=str(path), tckdd_keypoints=300)
    odo = run(frames, config, stamps=False, n=3)
    assert odo.policy.front_end.rotations == 1 and not odo.policy.front_end.model.training
    assert len(odo.poses) == 3 and all(np.isfinite(p).all() for p in odo.poses)
    assert not any(r.lost for r in odo.frames)
    assert {r.guess for r in odo.frames} <= {"constant_velocity", "ransac"}
    # an untrained model may be rejected, never followed blindly: 0.029 m over 1.75 m measured (without the
    # scan-to-scan bootstrap 2.2 m)
    assert drift(odo.poses, gt[:3])[0] < 0.09
    # saliency gating: each map point takes the uncertainty of its nearest level-0 point within 2·β·v
    level0, saliency = (t.double().numpy() for t in odo.policy.front_end.saliency())
    frame = odo.preprocess(torch.tensor(frames[2].points), None, np.eye(4)).frame
    u = odo.policy.front_end.uncertainty(frame).numpy()
    d = np.linalg.norm(frame.double().numpy()[:, None] - level0[None], axis=-1)
    radius = 2 * config.preprocessing.beta * config.map.voxel_size
    expected = np.where(d.min(1) <= radius, saliency[d.argmin(1)], np.inf)
    np.testing.assert_allclose(u, expected, rtol=1e-6)
    gate = float(np.median(saliency))
    gated = run(frames, OdometryConfig(mode="tckdd", model_path=str(path), tckdd_keypoints=300,
                                       point_max_uncertainty=gate), stamps=False, n=3)
    assert 0 < gated.map.num_points + gated.map.num_surfels < odo.map.num_points + odo.map.num_surfels


def test_map_memory_below_kiss_icp():
    """Surfels replace the points of planar voxels: the map stays under 0.8× KISS-ICP's points × 12 bytes."""
    kiss_icp = pytest.importorskip("kiss_icp.kiss_icp")
    from kiss_icp.config import load_config

    frames, _, _, _ = sequence(False)
    kiss = kiss_icp.KissICP(load_config(None))
    for f in frames:
        kiss.register_frame(f.points.astype(np.float64), np.zeros(0))
    odo = run(frames, stamps=False)
    flat = run(frames, OdometryConfig(plane_tolerance=1e-9), stamps=False)  # no voxel passes the surfel test
    assert flat.map.num_surfels == 0 and odo.map.num_surfels > 1000
    assert odo.map.memory_bytes() <= 0.8 * kiss.local_map.point_cloud().shape[0] * 12
    assert odo.map.memory_bytes() < 0.85 * flat.map.memory_bytes()


def test_bad_frames_keep_prediction_and_never_crash():
    frames, _, _, _ = sequence(False, n_azimuth=500)
    odo = KDDOdometry(ICP)
    odo.register_frame(frames[0].points)
    odo.register_frame(frames[1].points)
    prediction = odo.poses[-1] @ (np.linalg.inv(odo.poses[-2]) @ odo.poses[-1])
    pose = odo.register_frame(np.zeros((0, 3), dtype=np.float32))
    assert odo.frames[-1].lost
    np.testing.assert_allclose(pose, prediction)
    odo.register_frame(np.random.default_rng(0).normal(size=(5, 3)))  # tiny
    assert odo.frames[-1].lost and np.isfinite(odo.poses[-1]).all()
    odo.register_frame(np.full((200, 3), 150.0))  # everything beyond max_range
    assert odo.frames[-1].lost and odo.frames[-1].scan.shape == (0, 3)
    with pytest.raises(ValueError, match="points"):
        odo.register_frame(np.full((10, 3), np.nan))
    with pytest.raises(ValueError, match="timestamps"):
        odo.register_frame(frames[2].points, np.zeros(3))
    with pytest.raises(ValueError, match="timestamps"):
        odo.register_frame(frames[2].points, np.full(frames[2].points.shape[0], np.inf))
    with pytest.raises(TypeError, match="points"):
        odo.register_frame([[0.0, 0.0, 0.0]])
    odo.reset()
    assert odo.poses == [] and odo.map.empty


def test_one_nan_point_or_stamp_is_refused_and_changes_nothing():
    """A sweep with a single NaN or inf coordinate or timestamp among its points raises ``ValueError`` (the
    preprocess pass counts them) and leaves the odometry as it was: the next sweeps give the poses of a run that
    never saw it."""
    frames, _, _, _ = sequence(True, n_azimuth=500)
    clean, hit = KDDOdometry(ICP), KDDOdometry(ICP)
    for f in frames[:2]:
        clean.register_frame(f.points, f.timestamps)
        hit.register_frame(f.points, f.timestamps)
    bad = frames[2].points.copy()
    bad[len(bad) // 2, 1] = np.nan
    with pytest.raises(ValueError, match="points contains NaN or inf"):
        hit.register_frame(bad, frames[2].timestamps)
    stamps = frames[2].timestamps.astype(np.float64)
    stamps[-1] = -np.inf
    with pytest.raises(ValueError, match="timestamps contains NaN or inf"):
        hit.register_frame(frames[2].points, stamps)
    for f in frames[2:4]:
        clean.register_frame(f.points, f.timestamps)
        hit.register_frame(f.points, f.timestamps)
    assert len(hit.poses) == len(clean.poses) == 4
    np.testing.assert_array_equal(np.stack(hit.poses), np.stack(clean.poses))


def test_timestamps_in_seconds_equal_fractions():
    """Seconds are rescaled by their own range: the same as the equivalent sweep fractions."""
    frames, _, _, _ = sequence(True)
    a, b = KDDOdometry(ICP), KDDOdometry(ICP)
    for i, f in enumerate(frames[:3]):
        s = f.timestamps.astype(np.float64)
        a.register_frame(f.points, (s - s.min()) / (s.max() - s.min()))
        b.register_frame(f.points, 1000.0 + 0.1 * i + 0.1 * s)
    np.testing.assert_allclose(a.poses[-1], b.poses[-1], atol=1e-5)


def test_open3d_input():
    o3d = pytest.importorskip("open3d")
    frames, _, _, _ = sequence(False, n_azimuth=500)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(frames[0].points.astype(np.float64)))
    odo = KDDOdometry(ICP)
    np.testing.assert_array_equal(odo.register_frame(pc), np.eye(4))
    assert odo.frames[-1].scan.shape[0] > 0


def test_auto_mode_follows_the_shipped_weights(tmp_path, monkeypatch):
    """``mode="auto"`` (the default) is TCKDD when ``tckdd_kitti.pt`` is shipped or a ``model_path`` is given,
    else ICP; the odometry resolves it (the config keeps ``"auto"``)."""
    from kdd_warp.models import tckdd

    monkeypatch.setattr(tckdd, "WEIGHTS", tmp_path)
    assert KDDOdometry(OdometryConfig()).mode == "icp"
    tckdd.TCKDD(width=0.0625, seed=3).save(tmp_path / "tckdd_kitti.pt")
    config = OdometryConfig()
    assert config.front_end.mode == "auto" and KDDOdometry(config).mode == "tckdd"
    assert config.front_end.weights_path == str(tmp_path / "tckdd_kitti.pt")
    assert KDDOdometry(OdometryConfig(mode="icp")).mode == "icp"
    (tmp_path / "tckdd_kitti.pt").unlink()
    assert OdometryConfig(model_path=str(tmp_path / "x.pt"), mode="icp").front_end.resolved_mode() == "icp"
    with pytest.raises(ValueError, match="checkpoint"):
        KDDOdometry(OdometryConfig(model_path=str(tmp_path / "missing.pt")))  # auto + a model path = tckdd


def test_auto_schedule_runs_tckdd_on_every_sweep_on_cuda_only(device):
    """``front_end_schedule="auto"`` (the default): every sweep for the TCKDD front-end on CUDA, the doubt rule for
    every other front-end and on the CPU; a named schedule is kept. The odometry resolves it (the config keeps
    ``"auto"``) and its summary reports the resolved one."""
    from kdd_warp.odometry.config import resolve_schedule

    assert [resolve_schedule("auto", mode, kind) for mode in ("tckdd", "fpfh", "icp") for kind in ("cuda", "cpu")] \
        == ["always", "doubt", "doubt", "doubt", "doubt", "doubt"]
    assert resolve_schedule("doubt", "tckdd", "cuda") == "doubt"
    assert resolve_schedule("always", "icp", "cpu") == "always"
    config = OdometryConfig(mode="tckdd")
    odo = KDDOdometry(config, device=device)
    expected = "always" if device.startswith("cuda") else "doubt"
    assert config.front_end.front_end_schedule == "auto" and odo.schedule == expected
    assert odo.front_end_summary().schedule == expected


def test_config_yaml_roundtrip_and_validation(tmp_path):
    c = OdometryConfig(voxel_size=0.5, mode="fpfh", max_range=80.0)
    c.save_yaml(tmp_path / "odo.yaml")
    assert OdometryConfig.load_yaml(tmp_path / "odo.yaml") == c
    (tmp_path / "bad.yaml").write_text("voxel_sise: 1.0\n")
    with pytest.raises(ValueError, match="voxel_sise"):
        OdometryConfig.load_yaml(tmp_path / "bad.yaml")
    with pytest.raises(ValueError, match="voxel_size"):
        OdometryConfig(voxel_size=-1.0)
    with pytest.raises(ValueError, match="mode"):
        OdometryConfig(mode="gicp")
    with pytest.raises(ValueError, match="min_range"):
        OdometryConfig(min_range=200.0)
    with pytest.raises(ValueError, match="surfel_min_points"):
        OdometryConfig(surfel_min_points=0)
    with pytest.raises(ValueError, match="tckdd_rotations"):
        OdometryConfig(tckdd_rotations=0)
    with pytest.raises(ValueError, match="guess_support_margin"):
        OdometryConfig(guess_support_margin=-0.1)
    for name, bad in (("front_end_schedule", "sometimes"), ("doubt_support_ratio", 1.5), ("jump_support_ratio", -0.1),
                      ("doubt_correction", 0.0), ("support_window", 0), ("doubt_support_ratio", math.nan)):
        with pytest.raises(ValueError, match=name):
            OdometryConfig(**{name: bad})
    with pytest.raises(TypeError, match="config"):
        KDDOdometry(config={"voxel_size": 1.0})
    d = OdometryConfig()
    assert (d.map.voxel_size, d.map.max_points_per_voxel, d.preprocessing.alpha, d.preprocessing.beta,
            d.preprocessing.max_range) == (1.0, 20, 0.5, 1.5, 100.0)


def test_initial_pose_moves_the_world_frame():
    """The world frame is the first sweep's end-of-sweep frame; ``initial_pose`` (far from the origin, turned)
    puts it elsewhere: the first pose is ``initial_pose``, and every later one ``initial_pose @`` the truth within
    the drift bounds (the map's voxels are aligned with the world frame, so the two runs differ by a few mm)."""
    frames, gt, _, _ = sequence(True)
    T0 = se3_exp(np.array([0.0, 0.0, 0.0, 0.2, -0.1, 0.9]))
    T0[:3, 3] = (4.0e5, -2.0e3, 30.0)
    default = run(frames, n=5)
    moved = KDDOdometry(ICP, initial_pose=T0)
    for f in frames[:5]:
        moved.register_frame(f.points, f.timestamps)
    np.testing.assert_array_equal(default.poses[0], np.eye(4))
    np.testing.assert_allclose(moved.poses[0], T0, rtol=0, atol=1e-12)
    for a, b in zip(default.poses, moved.poses, strict=True):  # measured: up to 7 mm, 0.02 deg (frame 4)
        E = np.linalg.inv(T0 @ a) @ b
        assert np.linalg.norm(E[:3, 3]) < 0.02 and np.rad2deg(rotation_angle(E[:3, :3])) < 0.05
    trans, rot = drift(moved.poses, gt[:5])
    assert trans < DRIFT_BOUNDS[True][0] and rot < 0.25, (trans, rot)
    with pytest.raises(ValueError, match="initial_pose"):
        KDDOdometry(ICP, initial_pose=np.eye(3))
