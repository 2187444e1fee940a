"""Trajectory metrics against hand-computed cases and an independent alignment (scipy)."""

from __future__ import annotations

import numpy as np
import pytest

from kdd_warp.evaluation.metrics import (
    KITTI_LENGTHS,
    absolute_trajectory_error,
    aligned_position_errors,
    associate,
    kitti_errors,
    read_poses,
    relative_pose_error,
    trajectory_metrics,
    umeyama,
    write_kitti_poses,
    write_tum_poses,
)
from kdd_warp.evaluation.plots import plot_map, plot_trajectories, trajectory_figure

Rotation = pytest.importorskip("scipy.spatial.transform", reason="scipy is a test-only dependency").Rotation


def _straight(n: int, step: float = 1.0) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n) * step
    return poses


def _yawing(n: int, rate: float) -> np.ndarray:
    """1 m steps along x; orientation yawed by ``rate`` rad per frame (positions unchanged)."""
    poses = _straight(n)
    poses[:, :3, :3] = Rotation.from_euler("z", np.arange(n)[:, None] * rate).as_matrix()
    return poses


def test_kitti_constant_scale_drift():
    gt = _straight(1001)  # 1000 m in 1 m steps
    eps = 0.01
    est = gt.copy()
    est[:, 0, 3] *= 1 + eps
    e = kitti_errors(gt, est)
    assert e.standard and e.lengths == KITTI_LENGTHS
    # By hand (devkit): a segment of length L from frame f ends at frame f + L + 1 (the first frame whose
    # distance *exceeds* L), so its translation error is eps·(L + 1) over L.
    expected = []
    for length in KITTI_LENGTHS:
        starts = np.arange(0, 1001, 10)
        count = int(np.sum(starts + length + 1 <= 1000))
        expected += [eps * (length + 1) / length] * count
        assert e.per_length[length][2] == count
    assert e.n_segments == len(expected)
    assert e.translation_pct == pytest.approx(100 * np.mean(expected), rel=1e-9)
    assert e.rotation_deg_per_100m == pytest.approx(0.0, abs=1e-9)


def test_kitti_constant_rotation_drift():
    rate = 1e-4  # rad per frame = per metre
    gt = _straight(1001)
    est = _yawing(1001, rate)
    e = kitti_errors(gt, est)
    # A segment spanning L + 1 frames accumulates (L + 1)·rate of yaw error, divided by L.
    r = [np.degrees(rate * (length + 1) / length) * 100 for length in KITTI_LENGTHS]
    for length, value in zip(KITTI_LENGTHS, r, strict=True):
        assert e.per_length[length][1] == pytest.approx(value, rel=1e-6)


def test_kitti_short_sequence_is_labelled():
    gt = _straight(31)  # 30 m
    est = gt.copy()
    est[:, 0, 3] *= 1.02
    e = kitti_errors(gt, est)
    assert not e.standard and "SHORT" in e.label()
    assert e.lengths == (3.0, 6.0, 9.0, 12.0, 15.0, 18.0, 21.0, 24.0)
    assert e.translation_pct > 2.0
    assert kitti_errors(gt, gt).translation_pct == 0.0
    with pytest.raises(ValueError, match="no segment"):
        kitti_errors(gt, est, lengths=(100.0,))


def test_umeyama_against_scipy():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(200, 3)) * 10
    rot = Rotation.random(random_state=1)
    dst = rot.apply(src) + [3.0, -2.0, 1.0] + rng.normal(scale=0.1, size=src.shape)
    t, scale = umeyama(src, dst)
    ref, _ = Rotation.align_vectors(dst - dst.mean(0), src - src.mean(0))
    np.testing.assert_allclose(t[:3, :3], ref.as_matrix(), atol=1e-9)
    np.testing.assert_allclose(t[:3, 3], dst.mean(0) - ref.apply(src.mean(0)), atol=1e-9)
    assert scale == 1.0
    _, s = umeyama(src, 2.5 * dst, with_scale=True)
    assert s == pytest.approx(2.5, rel=1e-3)


def test_a_mirrored_estimate_does_not_align():
    """A reflection is not a rigid motion: an estimate mirrored through a plane keeps a large ATE, the alignment is a
    proper rotation (det +1), and ATE stays what the best rotation gives (scipy's, with its reflection guard)."""
    t = np.linspace(0, 4 * np.pi, 200)
    gt = np.tile(np.eye(4), (200, 1, 1))
    gt[:, :3, 3] = np.stack([10 * np.cos(t), 10 * np.sin(t), 2.0 * t], axis=1)  # a helix: not planar
    mirrored = gt.copy()
    mirrored[:, 0, 3] *= -1.0
    transform, _ = umeyama(mirrored[:, :3, 3], gt[:, :3, 3])
    assert np.linalg.det(transform[:3, :3]) == pytest.approx(1.0)
    ate = absolute_trajectory_error(gt, mirrored)["rmse"]
    src, dst = mirrored[:, :3, 3], gt[:, :3, 3]
    rot, _ = Rotation.align_vectors(dst - dst.mean(0), src - src.mean(0))
    best = np.sqrt(np.mean(np.sum((rot.apply(src - src.mean(0)) + dst.mean(0) - dst) ** 2, axis=1)))
    assert ate == pytest.approx(best, rel=1e-6) and ate > 3.0


def test_ate_rigid_offset_and_noise():
    rng = np.random.default_rng(2)
    gt = _yawing(300, 0.01)
    gt[:, 1, 3] = np.sin(np.arange(300) / 30.0) * 20
    offset = np.eye(4)
    offset[:3, :3] = Rotation.from_euler("xyz", [0.1, -0.2, 0.7]).as_matrix()
    offset[:3, 3] = [5, -3, 2]
    est = offset @ gt  # the same trajectory in another world frame: no error after alignment
    assert absolute_trajectory_error(gt, est)["rmse"] < 1e-9
    noisy = est.copy()
    noise = rng.normal(scale=0.05, size=(300, 3))
    noisy[:, :3, 3] += noise
    ate = absolute_trajectory_error(gt, noisy)
    # Independent: align with scipy (Kabsch) and take the RMSE by hand.
    p, q = noisy[:, :3, 3], gt[:, :3, 3]
    rot, _ = Rotation.align_vectors(q - q.mean(0), p - p.mean(0))
    ref = np.sqrt(np.mean(np.sum((rot.apply(p - p.mean(0)) + q.mean(0) - q) ** 2, axis=1)))
    assert ate["rmse"] == pytest.approx(ref, rel=1e-9)
    assert 0.07 < ate["rmse"] < 0.10  # sqrt(3)·0.05 minus what the alignment absorbs


def test_rpe_hand_case():
    gt = _straight(11)
    est = gt.copy()
    est[5:, 1, 3] += 0.3  # one lateral jump between frames 4 and 5
    rpe = relative_pose_error(gt, est)
    assert rpe["translation_rmse"] == pytest.approx(np.sqrt(0.09 / 10))
    assert rpe["rotation_rmse_deg"] == 0.0
    yaw = relative_pose_error(_straight(11), _yawing(11, np.radians(2.0)))
    assert yaw["rotation_rmse_deg"] == pytest.approx(2.0, rel=1e-9)


def test_bad_inputs():
    gt = _straight(10)
    with pytest.raises(ValueError, match="est has 9"):
        kitti_errors(gt, gt[:9])
    with pytest.raises(ValueError, match="shape"):
        absolute_trajectory_error(gt, gt[:, :3])
    bad = gt.copy()
    bad[3, 0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        relative_pose_error(gt, bad)
    with pytest.raises(ValueError, match="delta"):
        relative_pose_error(gt, gt, delta=10)
    with pytest.raises(ValueError, match="does not move"):
        kitti_errors(np.tile(np.eye(4), (5, 1, 1)), np.tile(np.eye(4), (5, 1, 1)))


def test_read_poses_both_formats(tmp_path):
    poses = _yawing(5, 0.3)
    write_kitti_poses(tmp_path / "k.txt", poses)
    write_tum_poses(tmp_path / "t.txt", np.arange(5) * 0.1, poses)
    times, k = read_poses(tmp_path / "k.txt")
    assert times is None
    np.testing.assert_allclose(k, poses, atol=1e-8)
    times, t = read_poses(tmp_path / "t.txt")
    np.testing.assert_allclose(times, np.arange(5) * 0.1)
    np.testing.assert_allclose(t, poses, atol=1e-8)
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match="3 numbers"):
        read_poses(tmp_path / "bad.txt")


def test_plot_writes_png(tmp_path):
    gt = _yawing(50, 0.02)
    out = plot_trajectories(tmp_path / "traj.png", gt + 0.1, gt)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_trajectory_plot_shows_both_lines_and_the_ate(tmp_path):
    """The ground truth is drawn over the estimate (visible where they coincide) and the title carries the ATE."""
    from matplotlib.image import imread

    gt = _yawing(80, 0.02)
    est = gt.copy()
    est[:, 1, 3] += np.linspace(0, 1, 80) ** 2
    fig = trajectory_figure(est, gt, title="run", align="se3")
    ax = fig.axes[0]
    rmse = absolute_trajectory_error(gt, est)["rmse"]
    assert ax.get_title() == f"run: ATE {rmse:.3f} m (se3-aligned)"
    truth = next(line for line in ax.get_lines() if line.get_label() == "ground truth")
    assert truth.get_zorder() > ax.collections[0].get_zorder()
    image = imread(plot_trajectories(tmp_path / "same.png", gt, gt))  # coincident: only the drawn-over line shows
    dark = (image[..., :3].max(axis=-1) < 0.15).sum()
    assert dark > 300
    assert trajectory_figure(est).axes[0].get_title() == "trajectory"  # no ground truth: no ATE


def test_short_paths_give_no_infinite_errors():
    """10 % of a 3 cm path rounds to a 0 m segment: an error, not inf; the metrics dict says why, with null values."""
    tiny = _straight(4, 0.01)
    with pytest.raises(ValueError, match="too short"):
        kitti_errors(tiny, tiny)
    m = trajectory_metrics(tiny, tiny)
    assert m["kitti"]["translation_pct"] is None and "0.03 m" in m["kitti"]["reason"]
    assert m["ate"]["rmse"] < 1e-12
    short = kitti_errors(_straight(4, 0.1), _straight(4, 0.11))  # 0.3 m: only the lengths above 0 m
    assert min(short.lengths) > 0 and np.isfinite(short.translation_pct)


def _associate_brute_force(est_times, gt_times, max_diff):
    pairs = {}
    for i, t in enumerate(est_times):
        j = int(np.argmin(np.abs(gt_times - t)))
        d = abs(gt_times[j] - t)
        if d <= max_diff and (j not in pairs or d < pairs[j][1]):
            pairs[j] = (i, d)
    return sorted((i, j) for j, (i, _) in pairs.items())


def test_associate_against_brute_force():
    rng = np.random.default_rng(3)
    for trial in range(20):
        gt_times = rng.permutation(np.cumsum(rng.uniform(0.05, 0.15, 60)))  # unsorted on purpose
        est_times = np.concatenate([rng.choice(gt_times, 40) + rng.normal(0, 0.01, 40), rng.uniform(-1, 10, 10)])
        max_diff = [0.0, 0.005, 0.01, 0.05][trial % 4]
        i_est, i_gt = associate(est_times - 0.5, gt_times, max_diff, offset=0.5)
        assert list(zip(i_est.tolist(), i_gt.tolist(), strict=True)) == _associate_brute_force(est_times, gt_times,
                                                                                             max_diff)
    with pytest.raises(ValueError, match="max_diff"):
        associate(est_times, gt_times, -1.0)
    assert associate([], gt_times)[0].size == 0


def test_ate_alignment_options():
    gt = _yawing(60, 0.05)
    gt[:, 1, 3] = np.sin(np.arange(60) / 5.0)
    r = Rotation.from_euler("xyz", [0.1, -0.2, 0.7]).as_matrix()
    est = gt.copy()
    est[:, :3, 3] = 2.0 * gt[:, :3, 3] @ r.T + [3.0, -1.0, 0.5]
    sim3 = absolute_trajectory_error(gt, est, align="sim3")
    assert sim3["rmse"] < 1e-9 and sim3["scale"] == pytest.approx(0.5) and sim3["align"] == "sim3"
    assert absolute_trajectory_error(gt, est, align="se3")["rmse"] > 1.0
    shifted = gt.copy()
    shifted[:, :3, 3] += [0.3, 0.4, 0.0]
    assert absolute_trajectory_error(gt, shifted, align="none")["rmse"] == pytest.approx(0.5)
    assert absolute_trajectory_error(gt, shifted)["rmse"] < 1e-9
    with pytest.raises(ValueError, match="align"):
        absolute_trajectory_error(gt, est, align="SE3")
    aligned, err, scale = aligned_position_errors(gt, shifted, "none")
    np.testing.assert_allclose(err, 0.5)
    np.testing.assert_array_equal(aligned, shifted[:, :3, 3])
    assert scale == 1.0


def test_trajectory_plot_is_coloured_by_error(tmp_path):
    """With ground truth the estimate is drawn in the error colour map (blue = small, red = large), as evo's APE
    plot; without, one red line. Blue pixels exist only in the first."""
    from matplotlib.image import imread

    gt = _yawing(50, 0.02)
    est = gt.copy()
    est[:, 1, 3] += np.linspace(0, 2, 50) ** 2
    blue = []
    for name, truth in (("coloured.png", gt), ("plain.png", None)):
        image = imread(plot_trajectories(tmp_path / name, est, truth))
        blue.append(int(((image[..., 2] > 0.5) & (image[..., 0] < 0.2) & (image[..., 1] < 0.2)).sum()))
    assert blue[0] > 50 and blue[1] == 0
    points = np.random.default_rng(0).normal(size=(1000, 3)) * 20
    assert plot_map(tmp_path / "map.png", points, gt).read_bytes()[:4] == b"\x89PNG"
