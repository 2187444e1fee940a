"""Drives with sharp turns: the generator's turns (20–30° between sweeps, starting and stopping at sweep
boundaries) and the default odometry on such a drive against KISS-ICP and against the doubt rule without its turn
test."""

from __future__ import annotations

import math

import numpy as np
import pytest
from fast_turns import drive, run_kdd, run_kiss

from kdd_warp.datasets import FastTurns, SyntheticScene
from kdd_warp.evaluation.metrics import absolute_trajectory_error, relative_pose_error
from kdd_warp.odometry.config import OdometryConfig


def _yaw_steps(scene: SyntheticScene) -> np.ndarray:
    """Yaw change (degrees) from each frame to the next, in the earlier frame."""
    poses = scene.trajectory.poses(scene.frame_time(np.arange(scene.n_frames)))
    step = np.linalg.inv(poses[:-1]) @ poses[1:]
    return np.degrees(np.arctan2(step[:, 1, 0], step[:, 0, 0]))


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_turns_change_yaw_20_to_30_degrees_a_sweep(seed):
    scene = SyntheticScene(seed=seed, n_frames=60, speed=8.0, fast_turns=FastTurns())
    turns = scene.trajectory.turns
    assert turns.shape[0] >= 4
    start, end = turns[:, 0] * scene.rate_hz, turns[:, 1] * scene.rate_hz  # in sweeps
    np.testing.assert_allclose(start, np.round(start), atol=1e-9)  # turns start and stop at sweep boundaries
    np.testing.assert_allclose(end, np.round(end), atol=1e-9)
    assert np.all(np.round(end - start) >= 2) and np.all(start[1:] - end[:-1] >= 6)
    turning = np.zeros(scene.n_frames - 1, dtype=bool)  # step i: frame i to i + 1 = sweep i + 1
    for s, e in zip(np.round(start).astype(int), np.round(end).astype(int), strict=True):
        turning[s - 1:e - 1] = True
    steps = _yaw_steps(scene)
    assert np.all((np.abs(steps[turning]) >= 20.0) & (np.abs(steps[turning]) <= 30.0)), steps[turning]
    assert np.all(np.abs(steps[~turning]) < 1.5), steps[~turning]
    for s in np.round(start).astype(int):  # the prediction is a whole turn off where one starts and ends
        assert abs(steps[s - 1] - steps[s - 2]) >= 20.0
    for e in np.round(end).astype(int):
        assert abs(steps[e - 1] - steps[e - 2]) >= 20.0
    offset = np.cumsum(np.where(turning, steps, 0.0))  # each turn turns back toward the base heading
    assert np.all(np.abs(offset) < 90.0)


def test_turns_keep_the_seed_drive_before_the_first_turn():
    plain = SyntheticScene(seed=5, n_frames=40)
    turned = SyntheticScene(seed=5, n_frames=40, fast_turns=FastTurns(gap=(8, 8)))
    assert turned.trajectory.turns[0, 0] == pytest.approx(0.8)
    t = np.linspace(plain.t_min, 0.79, 200)
    np.testing.assert_array_equal(turned.trajectory.poses(t), plain.trajectory.poses(t))
    later = turned.trajectory.poses(np.array([2.0]))[0]
    assert not np.allclose(later, plain.trajectory.poses(np.array([2.0]))[0])
    again = SyntheticScene(seed=5, n_frames=40, fast_turns=FastTurns(gap=(8, 8)))
    np.testing.assert_array_equal(again.trajectory.turns, turned.trajectory.turns)
    np.testing.assert_array_equal(again.vertices, turned.vertices)


def test_turn_options():
    scene = SyntheticScene(seed=2, n_frames=50, fast_turns=FastTurns(degrees_per_sweep=(10.0, 10.0), sweeps=(4, 4),
                                                                     gap=(5, 5)))
    turns = scene.trajectory.turns
    np.testing.assert_allclose(np.abs(turns[:, 2]), math.radians(10.0) * scene.rate_hz)
    np.testing.assert_allclose((turns[:, 1] - turns[:, 0]) * scene.rate_hz, 4.0)
    np.testing.assert_allclose(turns[:, 0] * scene.rate_hz, 5.0 + 9.0 * np.arange(turns.shape[0]))
    pairs = turns[: turns.shape[0] // 2 * 2, 2].reshape(-1, 2)
    assert pairs.shape[0] >= 2 and np.all(pairs[:, 1] == -pairs[:, 0])  # 40° out, 40° back
    assert SyntheticScene(seed=2, n_frames=5, fast_turns=FastTurns(gap=(6, 6))).trajectory.turns.shape == (0, 3)


@pytest.mark.parametrize(("kwargs", "error"), [
    ({"degrees_per_sweep": (30.0, 20.0)}, ValueError),
    ({"degrees_per_sweep": (0.0, 20.0)}, ValueError),
    ({"degrees_per_sweep": (20.0, 50.0)}, ValueError),
    ({"degrees_per_sweep": (25.0, 30.0), "sweeps": (2, 3)}, ValueError),  # up to 90°: back onto the scene
    ({"degrees_per_sweep": (20.0, float("nan"))}, ValueError),
    ({"degrees_per_sweep": [20.0, 30.0]}, TypeError),
    ({"degrees_per_sweep": ("20", 30.0)}, TypeError),
    ({"sweeps": (2.5, 3)}, TypeError),
    ({"sweeps": (0, 3)}, ValueError),
    ({"gap": (5,)}, TypeError),
    ({"gap": (8, 4)}, ValueError),
])
def test_bad_turn_arguments(kwargs, error):
    with pytest.raises(error, match=next(iter(kwargs))):
        FastTurns(**kwargs)


def test_bad_fast_turns_type():
    with pytest.raises(TypeError, match="fast_turns"):
        SyntheticScene(seed=0, n_frames=4, fast_turns={"sweeps": (2, 3)})


def _accuracy(gt: np.ndarray, poses: np.ndarray) -> tuple[float, float, float]:
    """ATE (m), RPE translation (m) and rotation (°)."""
    rpe = relative_pose_error(gt, poses)
    return absolute_trajectory_error(gt, poses)["rmse"], rpe["translation_rmse"], rpe["rotation_rmse_deg"]


@pytest.mark.slow  # about a minute on 2 cores: two default runs with TCKDD in doubt, one KISS-ICP run
def test_default_follows_fast_turns_at_least_as_well_as_kiss_icp():
    """The first 20 sweeps of a distorted fast-turn drive (turns of 25° a sweep over sweeps 8–10, deskewed with
    the timestamps). Measured (CPU): default ATE 0.30 m, RPE 0.30 m / 2.0°; KISS-ICP (which follows no turn) 1.24 m,
    0.36 m / 9.4°; the default without the turn test (doubt_rotation=inf) 0.62 m, 0.69 m / 2.3°: after the turn
    ICP from the prediction turned a sweep 3° wrong with full support, and nothing asked the front-end."""
    pytest.importorskip("kiss_icp")
    frames, gt = drive(seed=0, n_frames=40, n_azimuth=700, sweeps=20)
    default = run_kdd(frames, OdometryConfig())
    assert default.mode == "tckdd"  # the shipped weights
    ours = _accuracy(gt, np.stack(default.poses))
    kiss = _accuracy(gt, run_kiss(frames))
    assert all(a <= b for a, b in zip(ours, kiss, strict=True)), (ours, kiss)
    no_turn_test = _accuracy(gt, np.stack(run_kdd(frames, OdometryConfig(doubt_rotation=math.inf)).poses))
    assert no_turn_test[0] > 1.5 * ours[0] and no_turn_test[1] > 1.5 * ours[1], (no_turn_test, ours)
    summary = default.front_end_summary()
    turns = [i for i in range(2, 20) if abs(_yaw(gt[i - 1], gt[i]) - _yaw(gt[i - 2], gt[i - 1])) > 20.0]
    assert turns == [8, 11]  # the turn's start and the sweep after its end: the prediction is 25° off
    assert all(default.frames[i].doubt for i in turns)
    assert summary.runs["tckdd"] <= len(frames) // 2  # the front-end stays occasional


def _yaw(a: np.ndarray, b: np.ndarray) -> float:
    step = np.linalg.inv(a) @ b
    return math.degrees(math.atan2(step[1, 0], step[0, 0]))
