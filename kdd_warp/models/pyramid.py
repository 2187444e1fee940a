"""The TCKDD input pyramid, built on the points' device: five grid-subsampled levels with their
convolution, pooling and upsampling neighbours (KPConv's preprocessing).

Level ``l`` has voxel ``v * 2^l``, convolution radius ``r * 2^l`` and influence ``sigma * 2^l``. Every level
is a barycentre subsample (the mean of each voxel's points, never a first point): level 0 of the input at ``v``,
level ``l > 0`` of level ``l - 1``'s points at ``v * 2^l``. Pooling neighbours (level ``l+1`` queries, level
``l`` supports) use the radius and limit of level ``l+1``; upsampling takes the 1 nearest coarse point (a
radius search over the coarse voxel's diagonal, within which a point's own voxel's barycentre always lies).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .. import _warp
from ..ops.neighbors import radius_search, support_bounds
from ..ops.subsample import subsample_counts

LEVELS = 5
UPSAMPLE_REACH = math.sqrt(3.0) * (1.0 + 1e-3)  # voxel diagonals, with a margin over float32 rounding


@dataclass(frozen=True)
class Preset:
    voxel_size: float
    radius: float
    sigma: float
    neighbor_limits: tuple[int, ...]

    def radius_at(self, level: int) -> float:
        return self.radius * 2**level

    def sigma_at(self, level: int) -> float:
        return self.sigma * 2**level


PRESETS = {
    "kitti": Preset(0.3, 0.9, 0.6, (34, 32, 34, 34, 39)),
    "3dmatch": Preset(0.03, 0.075, 0.06, (37, 31, 34, 37, 35)),
}


@dataclass
class Pyramid:
    """Per level: ``points [N_l, 3]`` float32, ``lengths`` (host ints per cloud), ``neighbors [N_l, H_l]``;
    between levels: ``pools[l] [N_{l+1}, H_{l+1}]`` into level ``l`` and ``upsamples[l] [N_l, 1]`` into
    level ``l+1``. All index tensors are int64 on the points' device, padded with the support count. ``real``
    (``[LEVELS]`` int64 on the device, or None): a pyramid :meth:`padded` to fixed level sizes, whose level ``l``
    holds ``real[l]`` points and then padding rows (at the origin, no neighbours, never a neighbour)."""

    points: list[torch.Tensor]
    lengths: list[list[int]]
    neighbors: list[torch.Tensor]
    pools: list[torch.Tensor]
    upsamples: list[torch.Tensor]
    real: torch.Tensor | None = None

    def padded(self, capacities: list[int]) -> Pyramid:
        """This one-cloud pyramid with level ``l`` padded to ``capacities[l]`` rows (at least its size), the index
        tables' padding value moved to the new sizes (see ``real``)."""
        sizes = [p.shape[0] for p in self.points]
        device = self.points[0].device

        def table(index: torch.Tensor, rows: int, supports: int, capacity: int) -> torch.Tensor:
            out = index.new_full((rows, index.shape[1]), capacity)
            out[:index.shape[0]] = torch.where(index == supports, capacity, index)
            return out

        points = []
        for p, capacity in zip(self.points, capacities, strict=True):
            out = p.new_zeros((capacity, 3))
            out[:p.shape[0]] = p
            points.append(out)
        c = capacities
        return Pyramid(points, [[size] for size in c],
                       [table(n, c[l], sizes[l], c[l]) for l, n in enumerate(self.neighbors)],
                       [table(n, c[l + 1], sizes[l], c[l]) for l, n in enumerate(self.pools)],
                       [table(n, c[l], sizes[l + 1], c[l + 1]) for l, n in enumerate(self.upsamples)],
                       _warp.to_device(sizes, torch.int64, device))

    def turned(self, rotations: int, turns: torch.Tensor | None = None) -> Pyramid:
        """``rotations`` copies of this one-cloud pyramid stacked, copy ``r`` turned about z by ``2·pi·r /
        rotations`` (the same neighbourhoods, each copy's indices into its own rows); ``turns``: the
        :func:`turn_matrices`, when the caller holds them (a graph capture cannot copy them to the device)."""
        turns_t = turn_matrices(rotations, self.points[0].device) if turns is None else turns
        sizes = [p.shape[0] for p in self.points]

        def stacked(index: torch.Tensor, supports: int) -> torch.Tensor:
            offsets = supports * torch.arange(rotations, device=index.device).view(-1, 1, 1)
            copies = torch.where(index == supports, rotations * supports, index + offsets)
            return copies.reshape(-1, index.shape[1])

        return Pyramid([torch.cat([p @ turn_t for turn_t in turns_t]) for p in self.points],
                       [lengths * rotations for lengths in self.lengths],
                       [stacked(n, sizes[l]) for l, n in enumerate(self.neighbors)],
                       [stacked(n, sizes[l]) for l, n in enumerate(self.pools)],
                       [stacked(n, sizes[l + 1]) for l, n in enumerate(self.upsamples)], self.real)


def turn_matrices(rotations: int, device: torch.device) -> torch.Tensor:
    """``[R, 3, 3]`` float32 turns about z by ``2·pi·r / R``, transposed (they turn row vectors: ``p @ turn``)."""
    angles = [2 * math.pi * r / rotations for r in range(rotations)]
    return _warp.to_device([[[math.cos(a), math.sin(a), 0.0], [-math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]]
                            for a in angles], torch.float32, device)


def get_preset(preset: str | Preset) -> Preset:
    if isinstance(preset, Preset):
        return preset
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)} or a Preset, got {preset!r}")
    return PRESETS[preset]


@torch.no_grad()
def build_pyramid(points: torch.Tensor, lengths: list[int], preset: Preset, levels: int = LEVELS) -> Pyramid:
    """Unchecked: ``points [N, 3]`` float (a stacked batch split by host ``lengths``)."""
    pts, lens = [], []
    current, current_lengths = points.float().contiguous(), lengths
    for level in range(levels):
        (current, _, _), current_lengths = subsample_counts(current, preset.voxel_size * 2**level, current_lengths,
                                                            "barycenter")
        pts.append(current.contiguous())
        lens.append(current_lengths)
    limits = preset.neighbor_limits
    boxes = support_bounds(list(zip(pts, lens, strict=True)), "points")  # every level's, in one host read
    neighbors = [radius_search(pts[l], pts[l], preset.radius_at(l), limits[l], lens[l], lens[l], bounds=boxes[l])[0]
                 for l in range(levels)]
    pools = [radius_search(pts[l + 1], pts[l], preset.radius_at(l + 1), limits[l + 1], lens[l + 1], lens[l],
                           bounds=boxes[l])[0] for l in range(levels - 1)]
    # the nearest coarse point is within the coarse voxel's diagonal: its own voxel's barycentre is (a radius search
    # of one neighbour finds it, no kNN radius guess and retries)
    upsamples = [radius_search(pts[l], pts[l + 1], UPSAMPLE_REACH * preset.voxel_size * 2 ** (l + 1), 1, lens[l],
                               lens[l + 1], bounds=boxes[l + 1])[0] for l in range(levels - 1)]
    return Pyramid(pts, lens, neighbors, pools, upsamples)
