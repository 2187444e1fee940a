"""The sweep pass of many drives at once: :class:`~.sweep.ScanPreprocessor`'s crop, deskew and two-stage subsampling
over stacked sweeps (``kernels/batch_odometry.py``).

Each drive has its own first-point tables (segments of one buffer), deskew bounds and pose table; a point's drive
picks them. The flags are scanned over the stacked points, so the compacted outputs come out stacked drive after
drive, and each drive's rows are those of its single pass. A step costs seven launches, three scans and one host
read (every drive's three output sizes). Buffers are reused across steps, growing only when a larger batch comes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
import warp as wp

from .. import _warp
from .._limits import INT32_MAX
from ..kernels import batch_odometry as B
from ..kernels import preprocess as K
from ..kernels import voxel_hash
from ..ops.subsample import table_capacity
from ..se3 import se3_log
from .batch_voxel_map import stacked_rows
from .sweep import ScanPreprocessor, SweepClouds


class BatchPreprocessor:
    """The pass of ``preprocess`` (a :class:`ScanPreprocessor`: ranges, voxel sizes, device) over many sweeps."""

    def __init__(self, preprocess: ScanPreprocessor):
        self.min_range, self.max_range = preprocess.min_range, preprocess.max_range
        self.voxel_a, self.voxel_b = preprocess.voxel_a, preprocess.voxel_b
        self.device = preprocess.device
        self._shape = (-1, -1, -1)  # drives, points, table capacity allocated

    def _allocate(self, drives: int, n: int, capacity: int) -> None:
        d = self.device
        self._keys = torch.empty(2 * drives * capacity, dtype=torch.int64, device=d)
        self._first = torch.empty(2 * drives * capacity, dtype=torch.int32, device=d)
        self._slots = torch.empty((2, n), dtype=torch.int32, device=d)
        self._ints = torch.empty(6 * n, dtype=torch.int32, device=d)  # flags [3, n], ranks [3, n]
        self._stamps = torch.empty(n, dtype=torch.float64, device=d)
        self._moved = torch.empty((n, 3), dtype=torch.float32, device=d)
        self._counts = torch.zeros(3, dtype=torch.int32, device=d)
        self._bounds = torch.empty((drives, 2), dtype=torch.float64, device=d)
        self._rotations = torch.empty((drives, K.TABLE, 3, 3), dtype=torch.float64, device=d)
        self._translations = torch.empty((drives, K.TABLE, 3), dtype=torch.float64, device=d)
        self._shape = (drives, n, capacity)
        self._structs: dict[tuple, tuple[wp.array, wp.array, wp.array]] = {}

    def _tables(self, deskewed: tuple[bool, ...]) -> tuple[wp.array, wp.array, wp.array]:
        """The drives' stage-A and stage-B first-point tables (their segments of the allocated tables, the stacked
        slots) and their :class:`~kdd_warp.kernels.preprocess.Deskew` (stamps: the stacked ones where
        ``deskewed``), as Warp arrays; kept while the buffers are."""
        if deskewed not in self._structs:
            if len(self._structs) >= 64:
                self._structs.clear()
            w, device = _warp.to_warp, _warp.device_name(self.device)
            keys, first = self._keys.view(2, *self._shape[::2]), self._first.view(2, *self._shape[::2])
            stages = []
            for stage in range(2):
                tables = []
                for d in range(len(deskewed)):
                    table = voxel_hash.FirstPoints()
                    table.keys, table.first, table.slot = w(keys[stage, d]), w(first[stage, d]), w(self._slots[stage])
                    tables.append(table)
                stages.append(wp.array(tables, dtype=voxel_hash.FirstPoints, device=device))
            no_stamps = w(torch.empty(0, dtype=torch.float64, device=self.device))
            deskews = []
            for d in range(len(deskewed)):
                deskew = K.Deskew()
                deskew.bounds, deskew.rotations = w(self._bounds[d]), w(self._rotations[d], wp.mat33d)
                deskew.translations = w(self._translations[d], wp.vec3d)
                deskew.stamps = w(self._stamps) if deskewed[d] else no_stamps
                deskews.append(deskew)
            self._structs[deskewed] = (*stages, wp.array(deskews, dtype=K.Deskew, device=device))
        return self._structs[deskewed]

    def __call__(self, points: Sequence[torch.Tensor], stamps: Sequence[torch.Tensor | None],
                 motions: Sequence[np.ndarray]) -> list[SweepClouds]:
        """Per drive, ``ScanPreprocessor(points[d], stamps[d], motions[d])``: ``points[d]`` ``[N_d, 3]``
        float32/float64 on the device, optional ``stamps[d]`` ``[N_d]`` (None: no deskew), ``motions[d]`` 4×4.
        Unchecked (the pipeline validates)."""
        counts = [p.shape[0] for p in points]
        total = sum(counts)
        if total == 0:
            empty = torch.zeros((0, 3), dtype=torch.float32, device=self.device)
            return [SweepClouds(empty, empty, empty) for _ in points]
        drives, capacity = len(points), table_capacity(max(counts))
        if drives > self._shape[0] or total > self._shape[1] or capacity > self._shape[2]:
            rows = 1 << (max(total, self._shape[1]) - 1).bit_length()  # a power of two: sizes that creep up fit
            self._allocate(max(drives, self._shape[0]), rows, max(capacity, self._shape[2]))
        flags, ranks = self._ints[:6 * total].view(6, total).split([3, 3])
        p32 = torch.cat([p.float() for p in points]).contiguous()
        drive, starts = stacked_rows(counts, self.device)
        deskewed = tuple(s is not None for s in stamps)
        row = 0
        for s, n in zip(stamps, counts, strict=True):
            if s is not None:
                self._stamps[row:row + n] = s
            row += n
        w = _warp.to_warp
        with _warp.scoped(p32) as device:
            w(self._keys).fill_(-1)  # Warp fills on torch's stream: no torch thread pool on the hot path
            w(self._first).fill_(INT32_MAX)
            stage_a, stage_b, deskews = self._tables(deskewed)
            drive_w = w(drive)
            if any(deskewed):
                xi = np.stack([se3_log(m) if d else np.zeros(6) for m, d in zip(motions, deskewed, strict=True)])
                self._bounds[:drives, 0], self._bounds[:drives, 1] = math.inf, -math.inf
                wp.launch(B.stamp_ranges, total, device=device, inputs=[drive_w, deskews])
                wp.launch(B.sweep_tables, (drives, K.TABLE), device=device,
                          inputs=[wp.array(np.ascontiguousarray(xi[:, :3]), dtype=wp.vec3d, device=device),
                                  wp.array(np.ascontiguousarray(xi[:, 3:]), dtype=wp.vec3d, device=device), deskews])
            moved = w(self._moved[:total], wp.vec3)
            wp.launch(B.crop_deskew_voxelize, total, device=device,
                      inputs=[w(p32, wp.vec3), drive_w, self.min_range, self.max_range, deskews,
                              wp.float64(self.voxel_a), stage_a, moved])
            wp.launch(B.voxelize_firsts, total, device=device,
                      inputs=[drive_w, stage_a, moved, wp.float64(self.voxel_b), stage_b, w(flags)])
            wp.launch(B.mark_stage_b, total, device=device, inputs=[drive_w, stage_b, w(flags)])
            for level in range(3):
                wp.utils.array_scan(w(flags[level]), w(ranks[level]), inclusive=False)
            out = torch.empty((3 * total, 3), dtype=torch.float32, device=self.device)  # the caller keeps them
            levels = K.Levels()
            levels.flags, levels.ranks, levels.counts = w(flags), w(ranks), w(self._counts)
            wp.launch(K.compact, total, device=device, inputs=[moved, levels, w(out, wp.vec3)])
        rows = torch.cat([ranks, ranks[:, -1:] + flags[:, -1:]], 1)  # each point's output row, and the total
        ends = rows[:, starts.long()].tolist()  # the one host read: each drive's first row per level, the total
        first = {2: 0, 1: ends[2][-1], 0: ends[2][-1] + ends[1][-1]}  # the levels' rows in turn, stage B's first
        return [SweepClouds(*(out[first[level] + ends[level][d]:first[level] + ends[level][d + 1]]
                              for level in range(3))) for d in range(drives)]
