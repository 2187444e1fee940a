"""Training: pair sampling, augmentation, loss decrease, checkpoints/resume, DDP equivalence."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
import torch

from kdd_warp.models.train import (
    ScanPair,
    SequencePairs,
    add_arguments,
    load_pair_folder,
    random_rotation,
    run,
    save_pair,
    train,
    train_distributed,
)


def surfaces(rng: np.random.Generator, n: int) -> np.ndarray:
    """Random samples of a ground plane, two walls and a few poles in a 14 m square."""
    ground = np.c_[rng.uniform(-7, 7, (n // 2, 2)), rng.normal(0, 0.02, n // 2)]
    wall_x = np.c_[np.full(n // 6, 6.0), rng.uniform(-7, 7, n // 6), rng.uniform(0, 3, n // 6)]
    wall_y = np.c_[rng.uniform(-7, 2, n // 6), np.full(n // 6, -5.0), rng.uniform(0, 3, n // 6)]
    k = n - 2 * (n // 6) - n // 2
    centres = np.array([[-3.0, 2.0], [1.0, 4.0], [3.0, -1.0]])[rng.integers(0, 3, k)]
    poles = np.c_[centres + rng.normal(0, 0.15, (k, 2)), rng.uniform(0, 4, k)]
    return np.concatenate([ground, wall_x, wall_y, poles]).astype(np.float32)


def make_pair(seed: int = 0, n: int = 3000) -> ScanPair:
    rng = np.random.default_rng(seed)
    c, s = np.cos(0.3), np.sin(0.3)
    T = np.array([[c, -s, 0, 1.0], [s, c, 0, 0.5], [0, 0, 1, 0.1], [0, 0, 0, 1]])
    tgt = surfaces(rng, n)
    src_world = surfaces(rng, n)
    src = (src_world - T[:3, 3]) @ T[:3, :3]  # T maps src into tgt
    return ScanPair(src.astype(np.float32), tgt, T)


class FakeSequence:
    def __init__(self, n=30):
        self.poses = np.tile(np.eye(4), (n, 1, 1))
        self.poses[:, 0, 3] = np.arange(n) * 1.0
        self.poses[:, 1, 3] = np.arange(n) * 0.5

    def __len__(self):
        return len(self.poses)

    def __getitem__(self, i):
        return argparse.Namespace(points=np.full((5, 3), i, dtype=np.float32), pose=self.poses[i])


def test_sequence_pairs():
    seq = FakeSequence()
    pairs = SequencePairs(seq, min_distance=10.0)
    step = np.hypot(1.0, 0.5)
    gap = int(np.ceil(10.0 / step))
    assert pairs.indices == [(i, i + gap) for i in range(30 - gap)]
    p = pairs[2]
    assert np.all(p.tgt == 2) and np.all(p.src == 2 + gap)
    assert np.allclose(p.T_tgt_src, np.linalg.inv(seq.poses[2]) @ seq.poses[2 + gap])
    seq.poses = None
    with pytest.raises((ValueError, TypeError)):
        SequencePairs(seq)


def test_random_rotation_keeps_alignment_and_folder(tmp_path):
    pair = make_pair()
    # a pair whose target is exactly its source mapped by the pose stays exactly aligned
    tgt_pts = pair.src @ pair.T_tgt_src[:3, :3].T + pair.T_tgt_src[:3, 3]
    exact = ScanPair(pair.src, tgt_pts.astype(np.float32), pair.T_tgt_src)
    for max_tilt in (0.0, 10.0):
        r = random_rotation(exact, np.random.default_rng(2), max_tilt)
        assert np.allclose(r.src @ r.T_tgt_src[:3, :3].T + r.T_tgt_src[:3, 3], r.tgt, atol=1e-4)
        assert not np.allclose(r.src, exact.src)
        # a z-rotation keeps heights; a tilt moves them, at most by the chord of its bound
        shift = np.abs(r.src[:, 2] - exact.src[:, 2]).max()
        chord = 2 * np.linalg.norm(exact.src, axis=1).max() * np.sin(np.radians(max_tilt) / 2)
        assert shift < 1e-4 if max_tilt == 0 else 1e-3 < shift <= chord + 1e-4
    save_pair(tmp_path / "a.npz", pair)
    loaded = load_pair_folder(tmp_path)
    assert len(loaded) == 1 and np.array_equal(loaded[0].src, pair.src) and np.array_equal(loaded[0].T_tgt_src,
                                                                                            pair.T_tgt_src)
    with pytest.raises(FileNotFoundError):
        load_pair_folder(tmp_path / "none")


def test_loss_decreases_and_outputs(tmp_path):
    pairs = [make_pair(0, 1500)]
    model, history = train(pairs, width=0.0625, steps=8, lr=5e-3, out_dir=tmp_path, checkpoint_every=5,
                           augment=False, progress=False)
    assert len(history) == 8 and all(np.isfinite(history))
    assert np.mean(history[-2:]) < 0.9 * np.mean(history[:2]), history
    assert (tmp_path / "checkpoint.pt").is_file() and (tmp_path / "loss.png").stat().st_size > 1000
    assert (tmp_path / "tckdd.pt").is_file()


@pytest.fixture
def one_thread():
    """One torch thread: parallel CPU reductions may sum in another order from run to run, and the
    hardest-negative mining can turn a last-bit difference into a different loss."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_resume_continues_the_same_trajectory(tmp_path, one_thread):
    pairs = [make_pair(0, 1000), make_pair(1, 1000)]
    kwargs = dict(width=0.0625, lr=1e-3, progress=False, preset="kitti")
    _, straight = train(pairs, steps=3, **kwargs)
    train(pairs, steps=2, out_dir=tmp_path, **kwargs)
    _, resumed = train(pairs, steps=3, resume=tmp_path / "checkpoint.pt", **kwargs)
    np.testing.assert_allclose(resumed, straight, rtol=1e-5)
    # a resumed run trains at its own rate, not at the one stored with the optimizer state
    train(pairs, steps=4, resume=tmp_path / "checkpoint.pt", out_dir=tmp_path, **{**kwargs, "lr": 2e-4})
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert state["step"] == 4 and [g["lr"] for g in state["optimizer"]["param_groups"]] == [2e-4]


def test_run_from_pair_folder(tmp_path):
    save_pair(tmp_path / "p0.npz", make_pair(0, 800))
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args([str(tmp_path), "--source", "pairs", "--width", "0.0625", "--steps", "2",
                              "--device", "cpu", "--out", str(tmp_path / "run")])
    history = run(args)
    assert len(history) == 2 and (tmp_path / "run" / "tckdd.pt").is_file()
    with pytest.raises(ValueError, match="empty"):
        train([], steps=1)


@pytest.mark.slow
def test_distributed_matches_single_process():
    pairs = [make_pair(0, 1000), make_pair(1, 1000)]
    kwargs = dict(width=0.0625, steps=2, lr=3e-3, batch_pairs=2, seed=4)
    _, single = train(pairs, progress=False, **kwargs)
    double = train_distributed(pairs, 2, "cpu", **kwargs)
    np.testing.assert_allclose(double, single, rtol=1e-4)
    assert single[0] != single[-1]
