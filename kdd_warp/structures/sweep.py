"""ScanPreprocessor: the odometry's per-sweep crop, deskew and two-stage first-point voxel subsampling in one pass.

Buffers (hash tables, flags, outputs) live on the device and are reused across frames, growing only when a larger
sweep arrives; a frame costs five launches, three scans and one host read (the three output sizes). The outputs
are fresh tensors.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
import warp as wp

from .. import _warp
from .._limits import INT32_MAX
from ..kernels import preprocess as K
from ..kernels import voxel_hash
from ..ops.subsample import first_point_table, table_capacity
from ..se3 import se3_log


class SweepClouds(NamedTuple):
    """A preprocessed sweep, float32 ``[*, 3]`` in the end-of-sweep sensor frame: ``scan`` cropped (and deskewed),
    ``frame`` its ``voxel_a`` subsample (the map points), ``source`` that subsample's ``voxel_b`` subsample (the
    registration points)."""

    scan: torch.Tensor
    frame: torch.Tensor
    source: torch.Tensor


class ScanPreprocessor:
    """Crop to ``[min_range, max_range]``, deskew under a constant sweep motion, subsample at ``voxel_a`` (the map
    points) and, of those, at ``voxel_b`` (the registration points); first point per voxel, in input order. The
    crop keeps every voxel within the keys' ±2²⁰ voxels around the sensor (a larger ``max_range / voxel`` raises
    ``ValueError``: keys would alias)."""

    def __init__(self, min_range: float, max_range: float, voxel_a: float, voxel_b: float, device: torch.device):
        self.min_range, self.max_range = float(min_range), float(max_range)
        self.voxel_a, self.voxel_b = float(voxel_a), float(voxel_b)
        if not self.max_range < (voxel_hash.KEY_RANGE // 2 - 1) * min(self.voxel_a, self.voxel_b):
            raise ValueError(f"max_range {self.max_range} spans more than 2^{voxel_hash.BITS - 1} voxels of "
                             f"{min(self.voxel_a, self.voxel_b)} m: the voxel keys would alias")
        self.device = device
        self._n = -1

    def _allocate(self, n: int) -> None:
        d = self.device
        capacity = table_capacity(n)
        self._keys = torch.empty((2, capacity), dtype=torch.int64, device=d)
        self._first = torch.empty((2, capacity), dtype=torch.int32, device=d)
        self._ints = torch.empty(8 * n, dtype=torch.int32, device=d)  # slots [2, n], flags [3, n], ranks [3, n]
        self._moved = torch.empty((n, 3), dtype=torch.float32, device=d)
        self._counts = torch.zeros(3, dtype=torch.int32, device=d)
        self._bounds = torch.empty(2, dtype=torch.float64, device=d)
        self._rotations = torch.empty((K.TABLE, 3, 3), dtype=torch.float64, device=d)
        self._translations = torch.empty((K.TABLE, 3), dtype=torch.float64, device=d)
        self._no_stamps = torch.empty(0, dtype=torch.float64, device=d)
        self._n = n

    def __call__(self, points: torch.Tensor, stamps: torch.Tensor | None, motion: np.ndarray) -> SweepClouds:
        """``points`` ``[N, 3]`` float32/float64 and optional per-point ``stamps`` ``[N]`` (sweep fractions in
        ``[0, 1]`` or seconds; None: no deskew) on the preprocessor's device; ``motion`` the 4×4 sweep motion.
        Returns the :class:`SweepClouds`. Unchecked (the pipeline validates)."""
        n = points.shape[0]
        empty = torch.zeros((0, 3), dtype=torch.float32, device=self.device)
        if n == 0:
            return SweepClouds(empty, empty, empty)
        if n > self._n:
            self._allocate(n)
        p32 = points.float().contiguous()
        slots, flags, ranks = self._ints[:8 * n].view(8, n).split([2, 3, 3])
        xi = se3_log(motion)
        with _warp.scoped(p32) as device:
            w = _warp.to_warp
            w(self._keys).fill_(-1)  # Warp fills on torch's stream: no torch thread pool on the hot path
            w(self._first).fill_(INT32_MAX)
            stage_a, stage_b = (first_point_table(self._keys[s], self._first[s], slots[s]) for s in range(2))
            deskew = K.Deskew()
            deskew.bounds, deskew.rotations = w(self._bounds), w(self._rotations, wp.mat33d)
            deskew.translations = w(self._translations, wp.vec3d)
            deskew.stamps = w(self._no_stamps if stamps is None else stamps.double().contiguous())
            if stamps is not None:
                self._bounds[0], self._bounds[1] = math.inf, -math.inf
                wp.launch(K.stamp_range, n, device=device, inputs=[deskew])
                wp.launch(K.sweep_table, K.TABLE, device=device,
                          inputs=[wp.vec3d(*xi[:3].tolist()), wp.vec3d(*xi[3:].tolist()), deskew])
            moved = w(self._moved[:n], wp.vec3)
            wp.launch(K.crop_deskew_voxelize, n, device=device,
                      inputs=[w(p32, wp.vec3), self.min_range, self.max_range, deskew, wp.float64(self.voxel_a),
                              stage_a, moved])
            wp.launch(K.voxelize_firsts, n, device=device,
                      inputs=[stage_a, moved, wp.float64(self.voxel_b), stage_b, w(flags)])
            wp.launch(K.mark_stage_b, n, device=device, inputs=[stage_b, w(flags)])
            for level in range(3):
                wp.utils.array_scan(w(flags[level]), w(ranks[level]), inclusive=False)
            out = torch.empty((3, n, 3), dtype=torch.float32, device=self.device)  # the caller keeps the outputs
            levels = K.Levels()
            levels.flags, levels.ranks, levels.counts = w(flags), w(ranks), w(self._counts)
            wp.launch(K.compact, n, device=device, inputs=[moved, levels, w(out, wp.vec3)])
        scan, frame, source = (int(c) for c in self._counts.tolist())
        return SweepClouds(out[0, :scan], out[1, :frame], out[2, :source])
