"""The voxel maps of many drives, updated and searched together (``kernels/batch_odometry.py``).

:class:`VoxelMaps` keeps each drive's :class:`~.voxel_map.VoxelHashMap` (its own table, origin and growth) and runs
the map's hot steps for a set of drives in one launch each: the scan-to-map systems and the support counts of
stacked sources, and the integration of stacked sweeps (keys, a sort by drive then key, the run insert, the
surfel fit, the far-voxel removal). A drive's map ends as the single map's would: its contents do not depend on
its table's capacity, which the batch may grow earlier than the single map does (before an insert, so that no
claim is refused). Recentring and growth stay per drive (rare).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
import warp as wp

from .. import _warp
from ..kernels import batch_odometry as B
from ..kernels import voxel_map as K
from .batch_gauss_newton import BatchGaussNewton
from .gauss_newton import CUDA_THREADS
from .voxel_map import (
    HARD_LIMIT,
    LOAD_LIMIT,
    SystemLaunch,
    VoxelHashMap,
    _generations,
    _position,
    search_cache,
)

ROWS_PER_THREAD = 1  # a batched system thread's rows of a mean-sized drive on CUDA (see system_threads)


def system_threads(capacity: int, drives: int) -> int:
    """A batched system launch's threads per drive on CUDA, for stacked sources of ``capacity`` rows over ``drives``:
    ``ROWS_PER_THREAD`` rows of a mean drive per thread, at most ``CUDA_THREADS``. Every thread of a drive adds into
    its one row of sums (no partial rows), so more threads than its rows only add atomics there."""
    return max(1, min(CUDA_THREADS, math.ceil(capacity / (drives * ROWS_PER_THREAD))))


def row_starts(counts: Sequence[int], device: torch.device) -> torch.Tensor:
    """Of clouds of ``counts`` rows stacked: each cloud's first row (int32 ``[len(counts) + 1]``, the total last)."""
    return _warp.to_device(np.cumsum([0, *counts]), torch.int32, device)


def stacked_rows(counts: Sequence[int], device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Of clouds of ``counts`` rows stacked: ``(drive, starts)``, each row's position in ``counts`` (int32 ``[P]``)
    and :func:`row_starts`."""
    starts = row_starts(counts, device)
    rows = torch.arange(int(sum(counts)), dtype=torch.int32, device=device)
    # a binary search per row, no host read (torch.repeat_interleave's kernel took ~180 µs a call on an H100)
    return torch.bucketize(rows, starts[1:], out_int32=True, right=True), starts


class BatchScanInputs:
    """The device buffers the batched scan-to-map launches read when they run (as :class:`~.voxel_map.ScanInputs`
    for one drive): the stacked sensor-frame sources, each drive's first row, pair rule and support rule, and the
    stacked search cache. A captured loop over them replays on whatever :meth:`load` put there; the point buffers
    grow with the largest load (new buffers, a new ``generation``). Up to ``n`` drives."""

    def __init__(self, n: int, device: torch.device):
        self.device = torch.device(device)
        self.starts = _warp.Staged((n + 1,), torch.int32, self.device)
        self.starts_view = _warp.to_warp(self.starts.tensor)
        rule_bytes = n * K.PairRule.numpy_dtype()["itemsize"]
        self._rules = [_warp.Staged((rule_bytes,), torch.uint8, self.device) for _ in range(2)]
        self.rules, self.support_rules = (wp.array(ptr=r.tensor.data_ptr(), dtype=K.PairRule, shape=(n,),
                                                   device=_warp.device_name(self.device)) for r in self._rules)
        self._allocate(0)

    def _allocate(self, capacity: int) -> None:
        self._points = torch.zeros((capacity, 3), dtype=torch.float32, device=self.device)
        self.points = _warp.to_warp(self._points, wp.vec3)
        self.cache, self._cache_keys = search_cache(capacity, self.device)
        self.generation = next(_generations)

    @property
    def capacity(self) -> int:
        return self._points.shape[0]

    def load(self, sources: Sequence[torch.Tensor], max_distances: Sequence[float], kernel_scales: Sequence[float],
             surfel_range: float, support_radius: float) -> None:
        """Drive ``j``'s sensor-frame float32 ``sources[j]`` ``[M_j, 3]``, its pair rule (as
        :meth:`VoxelMaps.icp_launcher`'s) and the support rule (every range ``support_radius``); the search cache
        starts empty. Unchecked."""
        counts = [s.shape[0] for s in sources]
        total = sum(counts)
        if total > self.capacity:
            self._allocate(max(total, self.capacity + self.capacity // 4))
        if total:
            torch.cat(list(sources), out=self._points[:total])
        n = self.starts.tensor.shape[0] - 1
        starts = np.full(n + 1, total, dtype=np.int32)
        starts[:len(counts) + 1] = np.cumsum([0, *counts])
        self.starts.write(starts)
        m = len(counts)
        for staged, (distances, ranges, kernels) in zip(self._rules, ((max_distances, surfel_range**2, kernel_scales),
                                                                       (support_radius, support_radius**2,
                                                                        support_radius)), strict=True):
            rules = np.zeros(n, dtype=K.PairRule.numpy_dtype())
            rules["max_distance"][:m], rules["surfel_range2"][:m], rules["kernel"][:m] = distances, ranges, kernels
            staged.write(rules.view(np.uint8))
        self._cache_keys[:total].fill_(-1)  # no search yet (voxel keys are >= 0)


class VoxelMaps:
    """The drives' ``maps`` (one :class:`VoxelHashMap` each, one device, one configuration); methods take the
    drives they act on (indices into ``maps``), in the order of the stacked clouds they are given."""

    def __init__(self, maps: Sequence[VoxelHashMap]):
        self.maps = list(maps)
        first = self.maps[0]
        self.device = first.device
        self._wdevice = _warp.device_name(self.device)
        self.voxel_size = first.voxel_size
        self._tables: dict[tuple[int, ...], tuple[list[K.VoxelTable], wp.array]] = {}
        self._stats: dict[int, tuple[K.VoxelTable, int, int]] = {}  # drive -> (its table, live voxels, claimed)
        self._no_cache = search_cache(0, first.device)[0]  # an empty cache: every search runs
        self._launches: dict[tuple, SystemLaunch] = {}

    def tables(self, drives: Sequence[int]) -> wp.array:
        """The drives' current tables as a Warp array of :class:`~kdd_warp.kernels.voxel_map.VoxelTable` (kept
        while no drive's table changes: a rehash or a clear makes a new one)."""
        key, current = tuple(drives), [self.maps[d]._table for d in drives]
        kept = self._tables.get(key)
        if kept is None or any(a is not b for a, b in zip(kept[0], current, strict=True)):
            if len(self._tables) >= 64:  # drives come and go: keep the recent subsets only
                self._tables.clear()
            kept = self._tables[key] = (current, wp.array(current, dtype=K.VoxelTable, device=self._wdevice))
        return kept[1]

    def _width(self, drives: Sequence[int]) -> int:
        return max(self.maps[d].capacity for d in drives)

    def stats(self, drives: Sequence[int]) -> list[tuple[int, int]]:
        """Each drive's ``(live voxels, claimed slots)``: one launch and one host read for the drives whose table
        changed since it was last counted (an integration here, a rehash or a clear: maps change only so while
        they are batched)."""
        missing = [d for d in drives if self._stats.get(d, (None,))[0] is not self.maps[d]._table]
        if missing:
            stats = torch.zeros((len(missing), 2), dtype=torch.int32, device=self.device)
            with _warp.scoped(stats) as device:
                wp.launch(B.table_stats, (len(missing), self._width(missing)), device=device,
                          inputs=[self.tables(missing), _warp.to_warp(stats)])
            for d, (live, used) in zip(missing, stats.tolist(), strict=True):
                self._stats[d] = (self.maps[d]._table, live, used)
        return [self._stats[d][1:] for d in drives]

    def icp_launcher(self, drives: Sequence[int], inputs: BatchScanInputs, gn: BatchGaussNewton) -> SystemLaunch:
        """A recorded launch of every drive's scan-to-map system (as :meth:`VoxelHashMap.icp_launcher`, per drive
        its pair rule) over the stacked sources ``inputs`` holds (drive ``drives[j]``'s rows ``j``) on ``gn``'s
        runs of ``drives``, its ``key`` (equal while the tables and buffers it reads are the same: a captured loop
        over it can be replayed) and its ``support`` launch (the support rule, on ``gn.support_runs(drives)``).
        Unchecked (hot path)."""
        tables = self.tables(drives)
        key = (tuple(drives), tuple(self.maps[d]._generation for d in drives), inputs.generation, id(gn))
        known = self._launches.get(key)
        if known is not None:
            return known
        threads = 1 if self.device.type == "cpu" else system_threads(inputs.capacity, len(drives))
        with _warp.scoped(inputs.starts.tensor) as device:
            launch, support = (wp.launch(B.icp_systems, (len(drives), threads), device=device, record_cmd=True,
                                         inputs=[inputs.points, inputs.starts_view, wp.float64(self.voxel_size),
                                                 tables, cache, rules, threads, runs])
                               for cache, rules, runs in ((inputs.cache, inputs.rules, gn.runs(drives)),
                                                          (self._no_cache, inputs.support_rules,
                                                           gn.support_runs(drives))))
        if len(self._launches) >= 64:  # drives come and go: keep the recent subsets only
            self._launches.clear()
        system = self._launches[key] = SystemLaunch(launch.launch, key, support.launch)
        return system

    def integrate(self, drives: Sequence[int], points: torch.Tensor, counts: Sequence[int],
                  poses: Sequence[np.ndarray]) -> dict[int, Exception]:
        """:meth:`VoxelHashMap.integrate` of each drive's rows of the stacked sensor-frame ``points`` at its
        4×4 ``T_world_sensor`` pose. A drive whose recentring or growth raises is left out, its error returned
        (drive → exception); the others are integrated."""
        failed: dict[int, Exception] = {}
        rows = dict(zip(drives, zip(np.cumsum([0, *counts])[:-1].tolist(), counts, strict=True), strict=True))
        for d, pose in zip(drives, poses, strict=True):
            m = self.maps[d]
            try:
                _position(pose[:3, 3])
                if np.linalg.norm(pose[:3, 3] - m.origin) > m.recenter_distance:
                    m.recenter(pose[:3, 3])
            except Exception as e:  # noqa: BLE001 - the drive leaves the batch with its error
                failed[d] = e
        ready = [d for d in drives if d not in failed]
        for d, (live, used) in zip(ready, self.stats(ready), strict=True):
            m, n = self.maps[d], rows[d][1]
            m._used_bound = used
            try:  # room for every point to open a voxel: no claim is refused
                if used + n > int(HARD_LIMIT * m.capacity):
                    m._grow_for(live + n)
                elif used > LOAD_LIMIT * m.capacity:
                    m._grow_for(live)
            except Exception as e:  # noqa: BLE001
                failed[d] = e
        if failed:
            keep = [j for j, d in enumerate(drives) if d not in failed]
            index = [torch.arange(start, start + n) for start, n in (rows[drives[j]] for j in keep)]
            points = points[torch.cat(index).to(self.device)] if keep else points[:0]
            drives, counts, poses = ([x[j] for j in keep] for x in (drives, counts, poses))
        if drives:
            self._integrate(drives, points, counts, poses)
        return failed

    def _integrate(self, drives: Sequence[int], points: torch.Tensor, counts: Sequence[int],
                   poses: Sequence[np.ndarray]) -> None:
        maps = [self.maps[d] for d in drives]
        for d, m, n in zip(drives, maps, counts, strict=True):
            self._stats.pop(d, None)
            m._used_bound += n  # each point claims at most one slot (VoxelHashMap._insert's bound)
        first = maps[0]
        tables = self.tables(drives)
        n = points.shape[0]
        with _warp.scoped(points) as device:
            if n:
                w = _warp.to_warp
                drive, starts = stacked_rows(counts, self.device)
                transforms = _warp.to_device(np.stack([m.local_pose(p) for m, p in zip(maps, poses, strict=True)]),
                                             torch.float64, self.device)
                moved = torch.empty((n, 3), dtype=torch.float32, device=self.device)
                keys = torch.empty(n, dtype=torch.int64, device=self.device)
                wp.launch(B.insert_keys, n, device=device,
                          inputs=[w(points.float().contiguous(), wp.vec3), w(drive), w(transforms, wp.mat44d),
                                  wp.float64(self.voxel_size), w(moved, wp.vec3), w(keys)])
                sorted_keys, rows = torch.sort(keys, stable=True)  # by key, then by drive: per drive by key, stably
                _, by_drive = torch.sort(drive[rows], stable=True)
                order, sorted_keys = rows[by_drive], sorted_keys[by_drive]
                rules = np.zeros(len(maps), dtype=K.InsertRule.numpy_dtype())  # the drives' InsertRules
                rules["point_max_uncertainty"] = [m.point_max_uncertainty for m in maps]
                rules["voxel_max_uncertainty"] = [m.voxel_max_uncertainty for m in maps]
                rules["min_distance2"] = [m.min_point_distance**2 for m in maps]
                rules["max_used"] = [int(HARD_LIMIT * m.capacity) for m in maps]
                refused = torch.zeros(n, dtype=torch.int32, device=self.device)  # none: the tables have room
                wp.launch(B.insert_runs, n, device=device,
                          inputs=[w(sorted_keys), w(order), w(drive), w(starts), w(moved, wp.vec3),
                                  w(torch.empty(0, device=self.device)), tables,
                                  wp.array(rules, dtype=K.InsertRule, device=device), w(refused)])
            width = self._width(drives)
            wp.launch(B.fit_surfels, (len(drives), width), device=device,
                      inputs=[tables, first.surfel_min_points, wp.float64(first.plane_tolerance),
                              wp.float64((0.1 * self.voxel_size) ** 2)])
            positions = np.stack([p[:3, 3] - m.origin for m, p in zip(maps, poses, strict=True)])
            wp.launch(B.remove_far, (len(drives), width), device=device,
                      inputs=[tables, wp.float64(self.voxel_size),
                              wp.array(positions, dtype=wp.vec3d, device=device), wp.float64(first.max_range)])
