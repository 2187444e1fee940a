"""Scan-to-scan registration front-ends: keypoint descriptors (FPFH on a coarse subsample, or TCKDD keypoints and
descriptors), mutual nearest-neighbour matching and RANSAC.

It estimates the motion ``T_previous_current`` between consecutive sweeps without a motion prior, which is what
lets the odometry recover large steps (a standing start, a jerk) that the constant-velocity prediction misses.
Every call keeps the current sweep's features for the next one. Internal hot path: the unchecked op cores.
"""

from __future__ import annotations

import numpy as np
import torch

from ..ops.fpfh import fpfh_from_neighbors
from ..ops.matching import nearest_pairs
from ..ops.neighbors import SupportIndex, radius_search
from ..ops.normals import normals_from_neighbors
from ..ops.ransac import ransac
from ..ops.subsample import subsample
from .config import OdometryConfig

_NORMAL_NEIGHBORS = 30
_SAMPLE_SIZE = 3
_EDGE_RATIO = 0.9
_REFINE_ITERATIONS = 10


class _FrontEnd:
    """Matches each sweep's ``features`` to the previous sweep's and estimates the motion by RANSAC. ``cloud``:
    which of the sweep's ``(scan, frame, source)`` clouds (:class:`~.preprocess.ScanPreprocessor`) it describes."""

    cloud = 2

    def __init__(self, config: OdometryConfig):
        self.config = config
        self.reset()

    def reset(self) -> None:
        self._previous: tuple[torch.Tensor, torch.Tensor] | None = None

    def features(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def __call__(self, clouds: tuple[torch.Tensor, torch.Tensor, torch.Tensor]) -> tuple[np.ndarray | None, int]:
        """``(T_previous_current or None, RANSAC inliers)`` of a sweep's ``(scan, frame, source)``; None for the
        first sweep or when too few matches or inliers support a motion."""
        c = self.config
        current = self.features(clouds[self.cloud])
        previous, self._previous = self._previous, current
        if previous is None or min(current[0].shape[0], previous[0].shape[0]) < c.ransac_min_inliers:
            return None, 0
        nearest, _, back = nearest_pairs(current[1], previous[1], "l2")
        source = torch.nonzero(back[nearest] == torch.arange(nearest.shape[0], device=nearest.device),
                               as_tuple=True)[0]
        if source.numel() < c.ransac_min_inliers:
            return None, 0
        src = current[0][source].double().contiguous()
        tgt = previous[0][nearest[source]].double().contiguous()
        transform, mask, _ = ransac(src, tgt, c.ransac_hypotheses, _SAMPLE_SIZE, c.ransac_inlier_threshold,
                                    _EDGE_RATIO, 0, _REFINE_ITERATIONS)
        inliers = int(mask.sum())
        if transform is None or inliers < c.ransac_min_inliers:
            return None, inliers
        return transform.cpu().numpy(), inliers


class FPFHFrontEnd(_FrontEnd):
    """FPFH on the ``fpfh_voxel_size`` subsample of the registration points (``fpfh_*`` settings)."""

    def features(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(keypoints [K, 3], FPFH [K, 33])`` of a sweep."""
        c = self.config
        keypoints = subsample(points, c.fpfh_voxel_size, [points.shape[0]], "first")[0] if points.shape[0] else points
        n = keypoints.shape[0]
        near = radius_search(keypoints, keypoints, c.fpfh_normal_radius, _NORMAL_NEIGHBORS, [n], [n])[0]
        normals = normals_from_neighbors(keypoints, near, (0.0, 0.0, 0.0)).normals
        neighbors = radius_search(keypoints, keypoints, c.fpfh_radius, c.fpfh_max_neighbors, [n], [n])[0]
        return keypoints, fpfh_from_neighbors(keypoints, normals, neighbors)


class TCKDDFrontEnd(_FrontEnd):
    """TCKDD (checkpoint ``config.weights_path``, averaged over ``tckdd_rotations`` z-turns) on the cropped, deskewed
    scan, which the network subsamples to its own level-0 grid (0.3 m for the LiDAR weights: the density it was
    trained at): the ``tckdd_keypoints`` most salient level-0 points (lowest saliency uncertainty) and their
    descriptors. The last sweep's level-0 uncertainties also gate the map (:meth:`uncertainty`)."""

    cloud = 0

    def __init__(self, config: OdometryConfig, device: torch.device):
        from ..models.tckdd import TCKDD

        self.model = TCKDD.load(config.weights_path, map_location=device).eval()
        self.model.rotations = config.tckdd_rotations
        self._saliency: tuple[torch.Tensor, torch.Tensor] | None = None
        super().__init__(config)

    def features(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        from ..models.keypoints import select_keypoints

        with torch.no_grad():
            level0, descriptors, saliency = self.model(points)
        self._saliency = (level0, saliency)
        rows = select_keypoints(level0, saliency, min(self.config.tckdd_keypoints, level0.shape[0]))
        return level0[rows], descriptors[rows]

    def uncertainty(self, points: torch.Tensor) -> torch.Tensor:
        """``[N]`` float32 saliency uncertainty of each point (sensor frame of the last sweep described): that of
        its nearest level-0 point within ``2·β·v``, ``inf`` where there is none (an unseen region is not
        salient)."""
        level0, saliency = self._saliency
        c = self.config
        index = SupportIndex(level0, 2.0 * c.beta * c.voxel_size)
        nearest = index.query(points, 1)[0][:, 0]
        padded = torch.cat([saliency.float(), saliency.new_full((1,), torch.inf, dtype=torch.float32)])
        return padded[nearest]
