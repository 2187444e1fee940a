"""The odometry front-ends' scan-to-scan motion: only mutual nearest neighbours reach RANSAC (brute-force numpy
reference), and the motion is RANSAC's on them."""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.distance import cdist
from scipy.spatial.transform import Rotation

from kdd_warp.odometry.config import FrontEndConfig
from kdd_warp.odometry.frontend import FrontEnd
from kdd_warp.result import Features
from kdd_warp.structures.sweep import SweepClouds


class GivenFeatures(FrontEnd):
    """A front-end whose features are given per sweep (keyed by the sweep's cloud)."""

    name = "given"

    def __init__(self, config: FrontEndConfig, features: dict[int, Features]):
        self.given = features
        super().__init__(config)

    def features(self, points: torch.Tensor) -> Features:
        return self.given[id(points)]


def _rigid(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rotation.from_euler("z", rng.uniform(-0.5, 0.5)).as_matrix(), rng.uniform(-2, 2, 3)
    return T


def _apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def _mutual_reference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = cdist(a, b)
    forward, back = d.argmin(1), d.argmin(0)
    rows = np.nonzero(back[forward] == np.arange(len(a)))[0]
    return np.stack([rows, forward[rows]], 1)


def test_only_mutual_matches_reach_ransac():
    """Previous sweep: 30 keypoints seen again and 60 contested ones. Current sweep: the 30 moved by ``T``, 60
    blockers at random places carrying the contested descriptors exactly, and 60 distractors, moved by another
    motion ``T2``, carrying them with noise. The distractors' nearest previous descriptors are the contested ones,
    whose nearest current ones are the blockers: not mutual. With them, RANSAC would prefer ``T2`` (60 consistent
    pairs against 30); with mutual matches only it finds ``T`` with the 30 inliers the numpy reference counts."""
    rng = np.random.default_rng(0)
    seen, contested = rng.uniform(-20, 20, (30, 3)), rng.uniform(-20, 20, (60, 3))
    d_seen, d_contested = rng.normal(size=(30, 16)), rng.normal(size=(60, 16))
    T, T2 = _rigid(1), _rigid(2)
    previous = Features(np.concatenate([seen, contested]), np.concatenate([d_seen, d_contested]))
    current = Features(np.concatenate([_apply(np.linalg.inv(T), seen), rng.uniform(-20, 20, (60, 3)),
                                       _apply(np.linalg.inv(T2), contested)]),
                       np.concatenate([d_seen, d_contested, d_contested + rng.normal(0, 0.05, (60, 16))]))
    config = FrontEndConfig(mode="fpfh")

    mutual = _mutual_reference(current.descriptors, previous.descriptors)
    nearest = cdist(current.descriptors, previous.descriptors).argmin(1)
    residual = np.linalg.norm(_apply(T, current.keypoints[mutual[:, 0]]) - previous.keypoints[mutual[:, 1]], axis=1)
    expected_inliers = int((residual < config.ransac_inlier_threshold).sum())
    all_rows = np.arange(len(nearest))
    consistent_t2 = np.linalg.norm(_apply(T2, current.keypoints) - previous.keypoints[nearest], axis=1) < 1e-6
    assert expected_inliers == 30 and len(mutual) == 90 and consistent_t2[~np.isin(all_rows, mutual[:, 0])].sum() == 60

    clouds = [torch.zeros(1, 3), torch.zeros(1, 3)]
    given = {id(cloud): Features(*(torch.from_numpy(np.ascontiguousarray(a)).float() for a in f))
             for cloud, f in zip(clouds, (previous, current), strict=True)}
    front_end = GivenFeatures(config, given)
    assert front_end.motion() == (None, 0)  # no previous sweep
    for cloud in clouds:
        front_end.observe(SweepClouds(cloud, cloud, cloud))
    transform, inliers = front_end.motion()
    assert inliers == expected_inliers
    assert transform is not None and np.abs(transform - T).max() < 1e-4
