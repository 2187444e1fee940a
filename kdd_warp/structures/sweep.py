"""ScanPreprocessor: the odometry's per-sweep crop, deskew and two-stage first-point voxel subsampling in one pass.

Buffers (input, hash tables, flags, outputs) live on the device and are reused across frames, growing (by at least a
quarter) only when a larger sweep arrives. The pass (five launches, three scans) is captured once per buffer size and
deskew setting and replayed: a frame costs the input copies, one graph launch and one host read (the three output
sizes and the count of NaN/inf points and stamps, which the pass crops and then refuses: the finiteness check costs
no read of its own). The outputs are fresh tensors. :meth:`ScanPreprocessor.queue` and :meth:`~ScanPreprocessor.collect`
split a call in two, so that work queued between them (the odometry's scan-to-map run, reading
:attr:`~ScanPreprocessor.source_rows`) runs on while the host waits for the sizes' copy alone.
"""

from __future__ import annotations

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
        self._queued = 0  # the queued sweep's points

    def _allocate(self, n: int) -> None:
        """Buffers for sweeps of up to ``n`` points and their Warp views (the graphs captured over them)."""
        d, w = self.device, _warp.to_warp
        capacity = table_capacity(n)
        self._points = torch.zeros((n, 3), dtype=torch.float32, device=d)
        self._stamps = torch.zeros(n, dtype=torch.float64, device=d)
        self._staged = _warp.Staged((7,), torch.float64, d)  # one copy: the sweep motion's twist, the point count
        self._motion, self._count = self._staged.tensor[:6], _warp.count_slot(self._staged.tensor[6:])
        self._values = np.zeros(7)
        self._keys = torch.empty((2, capacity), dtype=torch.int64, device=d)
        self._first = torch.empty((2, capacity), dtype=torch.int32, device=d)
        ints = torch.empty(8 * n, dtype=torch.int32, device=d).view(8, n)  # slots [2, n], flags [3, n], ranks [3, n]
        slots, flags, ranks = ints.split([2, 3, 3])
        self._moved = torch.empty((n, 3), dtype=torch.float32, device=d)
        self._sizes = _warp.Readback((5,), torch.int32, d)  # the three sizes, then the non-finite counts
        self._counts = self._sizes.tensor
        self._out = torch.empty((3 * n, 3), dtype=torch.float32, device=d)  # source, frame, scan rows in turn
        self._stages = [first_point_table(self._keys[s], self._first[s], slots[s]) for s in range(2)]
        self._flags, self._ranks = [w(f) for f in flags], [w(r) for r in ranks]
        self._views = {"keys": w(self._keys), "first": w(self._first), "points": w(self._points, wp.vec3),
                       "count": w(self._count), "moved": w(self._moved, wp.vec3), "out": w(self._out, wp.vec3),
                       "nonfinite": w(self._counts[3:]), "source": w(self._out[:n], wp.vec3),
                       "source_count": w(self._counts[2:3])}
        self._levels = K.Levels()
        self._levels.flags, self._levels.ranks, self._levels.counts = w(flags), w(ranks), w(self._counts[:3])
        table = (w(torch.empty(2, dtype=torch.float64, device=d)),
                 w(torch.empty((K.TABLE, 3, 3), dtype=torch.float64, device=d), wp.mat33d),
                 w(torch.empty((K.TABLE, 3), dtype=torch.float64, device=d), wp.vec3d), w(self._motion))
        self._deskew = {}  # by deskewing: the same table, the stamps or none
        for deskewed, stamps in ((False, torch.empty(0, dtype=torch.float64, device=d)), (True, self._stamps)):
            deskew = K.Deskew()
            deskew.bounds, deskew.rotations, deskew.translations, deskew.motion = table
            deskew.stamps = w(stamps)
            self._deskew[deskewed] = deskew
        self._graphs: dict[bool, wp.Graph] = {}
        self._n = n

    def __call__(self, points: torch.Tensor, stamps: torch.Tensor | None, motion: np.ndarray) -> SweepClouds:
        """``points`` ``[N, 3]`` float32/float64 and optional per-point ``stamps`` ``[N]`` (sweep fractions in
        ``[0, 1]`` or seconds; None: no deskew) on the preprocessor's device; ``motion`` the 4×4 sweep motion.
        Returns the :class:`SweepClouds`; raises ``ValueError`` for NaN or inf points or stamps (the pipeline
        checks the rest)."""
        self.queue(points, stamps, motion)
        return self.collect()

    def queue(self, points: torch.Tensor, stamps: torch.Tensor | None, motion: np.ndarray) -> None:
        """Queue the pass over a sweep (the arguments of :meth:`__call__`) and the copy of its sizes; no wait.
        Until :meth:`collect`, :attr:`source_rows` holds its registration points."""
        n = self._queued = points.shape[0]
        if n == 0:
            return
        if n > self._n:  # with headroom: a slightly larger sweep does not rebuild the buffers and their graphs
            self._allocate(max(n, self._n + self._n // 4))
        self._points[:n].copy_(points)  # float32, as the pass reads it
        deskewed = stamps is not None
        if deskewed:  # the motion only moves stamped points
            self._stamps[:n].copy_(stamps)
            self._values[:6] = se3_log(motion)
        _warp.pack_count(self._values[6:], n)
        self._staged.write(self._values)
        with _warp.scoped(self._count) as device:
            if deskewed not in self._graphs:
                self._graphs[deskewed] = _warp.capture(device, lambda: self._pass(device, deskewed), (K,))
            wp.capture_launch(self._graphs[deskewed])
        self._sizes.queue()

    @property
    def source_rows(self) -> tuple[wp.array, wp.array]:
        """The queued sweep's registration points on the device, ``(rows, count)``: a ``wp.vec3`` array of the
        buffers' capacity and the 1-element int32 count of its valid rows (the pass writes both)."""
        return self._views["source"], self._views["source_count"]

    def collect(self) -> SweepClouds:
        """The :class:`SweepClouds` of the sweep :meth:`queue` queued (its sizes: one read, after the work queued
        since); ``ValueError`` for NaN or inf points or stamps."""
        if self._queued == 0:
            empty = torch.zeros((0, 3), dtype=torch.float32, device=self.device)
            return SweepClouds(empty, empty, empty)
        scan, frame, source, bad_points, bad_stamps = self._sizes.values().tolist()
        for name, bad in (("points", bad_points), ("timestamps", bad_stamps)):
            if bad:
                raise ValueError(f"{name} contains NaN or inf")
        rows = self._out[:source + frame + scan].clone()  # one copy: the three clouds are views of it
        return SweepClouds(rows[source + frame:], rows[source:source + frame], rows[:source])

    def _pass(self, device: str, deskewed: bool) -> None:
        """The pass over the buffers' capacity (the kernels read the sweep's size from ``count``)."""
        v, n, deskew = self._views, self._n, self._deskew[deskewed]
        v["keys"].fill_(-1)
        v["first"].fill_(INT32_MAX)
        v["nonfinite"].zero_()
        stage_a, stage_b = self._stages
        if deskewed:
            wp.launch(K.sweep_table, K.TABLE, device=device, inputs=[deskew])
            wp.launch(K.stamp_range, n, device=device, inputs=[deskew, v["count"]])
        wp.launch(K.crop_deskew_voxelize, n, device=device,
                  inputs=[v["points"], v["count"], self.min_range, self.max_range, deskew, wp.float64(self.voxel_a),
                          stage_a, v["moved"], v["nonfinite"]])
        flags = self._levels.flags
        wp.launch(K.voxelize_firsts, n, device=device,
                  inputs=[stage_a, v["moved"], wp.float64(self.voxel_b), stage_b, flags])
        wp.launch(K.mark_stage_b, n, device=device, inputs=[stage_b, flags])
        for level in range(3):
            wp.utils.array_scan(self._flags[level], self._ranks[level], inclusive=False)
        wp.launch(K.compact, n, device=device, inputs=[v["moved"], self._levels, v["out"]])
