"""Scan-to-scan registration front-ends: keypoint descriptors (FPFH on a coarse subsample, or TCKDD keypoints and
descriptors), mutual nearest-neighbour matching and RANSAC.

It estimates the motion ``T_previous_current`` between consecutive sweeps without a motion prior, which is what
lets the odometry recover large steps (a standing start, a jerk) that the constant-velocity prediction misses.
Features are computed lazily, at most once per sweep, and kept for the next one. Internal hot path: the unchecked
op cores.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from ..ops.fpfh import describe_fpfh
from ..ops.matching import mutual_pairs
from ..ops.neighbors import radius_search
from ..ops.ransac import ransac_matches
from ..ops.subsample import subsample
from ..result import Features
from ..structures.sweep import SweepClouds
from .config import FrontEndConfig

SAMPLE_SIZE = 3
EDGE_RATIO = 0.9  # Open3D's global-registration recipe; register() keeps ransac_register's 0.8
REFINE_ITERATIONS = 10


class Motion(NamedTuple):
    """``transform``: 4×4 float64 ``T_previous_current`` (``None`` when too few matches or inliers support one);
    ``inliers``: RANSAC's inlier count."""

    transform: np.ndarray | None
    inliers: int


class TCKDDFeatures(NamedTuple):
    """A sweep's TCKDD ``keypoints [K, 3]`` and ``descriptors [K, D]``, and every ``level0 [N0, 3]`` point with its
    ``saliency`` uncertainty ``[N0]``."""

    keypoints: torch.Tensor
    descriptors: torch.Tensor
    level0: torch.Tensor
    saliency: torch.Tensor


class FrontEnd:
    """Matches a sweep's :meth:`features` to the previous sweep's (mutual nearest neighbours) and estimates the
    motion by RANSAC. ``cloud``: which of the sweep's :class:`SweepClouds` it describes. Every sweep is
    :meth:`observe`-d (no work); features are computed only when :meth:`motion` needs them, once per sweep, so a
    front-end that runs on few frames costs nothing on the others."""

    cloud = "source"
    name = ""

    def __init__(self, config: FrontEndConfig):
        self.config = config
        self.reset()

    def reset(self) -> None:
        self._sweeps: list[list] = []  # [cloud, features or None] of the previous and the current sweep

    def features(self, points: torch.Tensor) -> Features:
        """A sweep's keypoints and descriptors (a front-end's own NamedTuple may hold more fields after them)."""
        raise NotImplementedError

    def observe(self, clouds: SweepClouds) -> None:
        """Make a sweep's clouds the current ones (the last current becomes the previous)."""
        self._sweeps = self._sweeps[-1:] + [[getattr(clouds, self.cloud), None]]

    def replace(self, clouds: SweepClouds) -> None:
        """The current sweep's clouds changed (deskewed again): forget its features."""
        self._sweeps[-1] = [getattr(clouds, self.cloud), None]

    def _described(self, k: int) -> Features:
        sweep = self._sweeps[k]
        if sweep[1] is None:
            sweep[1] = self.features(sweep[0])
        return sweep[1]

    def motion(self) -> Motion:
        """The :class:`Motion` from the previous to the current sweep; its transform is None without a previous
        sweep or when fewer than ``ransac_min_inliers`` mutual matches or RANSAC inliers support one."""
        c = self.config
        if len(self._sweeps) < 2:
            return Motion(None, 0)
        previous, current = self._described(0), self._described(1)
        if min(current.keypoints.shape[0], previous.keypoints.shape[0]) < c.ransac_min_inliers:
            return Motion(None, 0)
        matches = mutual_pairs(current.descriptors, previous.descriptors)
        if matches.shape[0] < c.ransac_min_inliers:
            return Motion(None, 0)
        fit = self.ransac(current, previous, matches)
        inliers = fit.count
        if fit.transform is None or inliers < c.ransac_min_inliers:
            return Motion(None, inliers)
        return Motion(fit.transform, inliers)

    def ransac(self, current: Features, previous: Features, matches: torch.Tensor):
        """RANSAC of the current keypoints onto the previous ones over the ``[C, 2]`` ``matches`` (the
        ``ransac_*`` settings): :func:`~kdd_warp.ops.ransac.ransac_matches`' fit."""
        c = self.config
        return ransac_matches(current.keypoints, previous.keypoints, matches, n_hypotheses=c.ransac_hypotheses,
                              sample_size=SAMPLE_SIZE, inlier_threshold=c.ransac_inlier_threshold,
                              edge_ratio=EDGE_RATIO, seed=0, refine_iterations=REFINE_ITERATIONS)


class FPFHFrontEnd(FrontEnd):
    """FPFH on the ``fpfh_voxel_size`` subsample of the registration points (``fpfh_*`` settings)."""

    name = "fpfh"

    def features(self, points: torch.Tensor) -> Features:
        """The sweep's ``fpfh_voxel_size`` subsample (first point of each voxel) and its FPFH ``[K, 33]``: normals
        within ``fpfh_normal_radius`` (facing the sensor), histograms over ``fpfh_max_neighbors`` within
        ``fpfh_radius``."""
        c = self.config
        keypoints = subsample(points, c.fpfh_voxel_size, [points.shape[0]], "first")[0] if points.shape[0] else points
        return Features(keypoints, describe_fpfh(keypoints, c.fpfh_normal_radius, c.fpfh_radius,
                                                 c.fpfh_max_neighbors))


class TCKDDFrontEnd(FrontEnd):
    """TCKDD (checkpoint ``config.weights_path``, loaded once per process and device, averaged over
    ``tckdd_rotations`` z-turns) on the cropped, deskewed scan, which the network subsamples to its own level-0 grid
    (0.3 m for the LiDAR weights: the density it was trained at): the ``tckdd_keypoints`` most salient level-0
    points (lowest saliency uncertainty) and their descriptors. The current sweep's level-0 uncertainties also gate
    the map (:meth:`uncertainty`, which describes the sweep if nothing has yet)."""

    cloud = "scan"
    name = "tckdd"

    def __init__(self, config: FrontEndConfig, device: torch.device, saliency_radius: float):
        from ..models.tckdd import load_cached

        self.model = load_cached(config.weights_path, device)
        self.rotations = config.tckdd_rotations
        self.saliency_radius = saliency_radius
        super().__init__(config)

    def features(self, points: torch.Tensor) -> TCKDDFeatures:
        """The most salient level-0 points and their descriptors, and every level-0 point with its saliency."""
        return self.select(*self.model.describe(points, self.rotations))

    def select(self, level0: torch.Tensor, descriptors: torch.Tensor, saliency: torch.Tensor) -> TCKDDFeatures:
        """The :class:`TCKDDFeatures` of a described sweep: its ``tckdd_keypoints`` most salient level-0 points."""
        from ..models.keypoints import keypoint_rows

        rows = keypoint_rows(level0, saliency, min(self.config.tckdd_keypoints, level0.shape[0]))  # no host read
        return TCKDDFeatures(level0[rows], descriptors[rows], level0, saliency)

    def saliency(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(level-0 points [N0, 3], saliency uncertainty [N0])`` of the current sweep (described if not yet)."""
        features = self._described(-1)
        return features.level0, features.saliency

    def uncertainty(self, points: torch.Tensor) -> torch.Tensor:
        """``[N]`` float32 saliency uncertainty of each point (sensor frame of the current sweep): that of its
        nearest level-0 point within ``saliency_radius`` (the odometry's: 2·β·v), ``inf`` where there is none (an
        unseen region is not salient)."""
        level0, saliency = self.saliency()  # a one-off search: the cached grids (an index would allocate its own)
        nearest = radius_search(points, level0, self.saliency_radius, 1, [points.shape[0]], [level0.shape[0]])[0][:, 0]
        padded = torch.cat([saliency.float(), saliency.new_full((1,), torch.inf, dtype=torch.float32)])
        return padded[nearest]
