"""VoxelHashMap: the local map of the odometry, a GPU-friendly voxel hash table (see :mod:`kdd_warp.kernels.voxel_map`).

Each voxel of edge ``v`` keeps up to ``N_max`` points at least ``min_point_distance`` apart (by default KISS-ICP's
``sqrt(v² / N_max)``). A voxel that reaches ``surfel_min_points`` points, all within ``plane_tolerance`` of their
least-squares plane and spread over it (RMS spread along the plane's shorter in-plane axis, the square root of
the middle eigenvalue of the points' covariance, at least ``v / 10``), becomes a surfel: the point nearest the
centroid plus the plane's normal (24 bytes instead of ``N × 12``), and it keeps no points; later points falling
into it are dropped. Flat ground and walls, most of a street scan, become surfels.
Saliency gating (optional): a point enters only if its uncertainty is at most
``point_max_uncertainty``, and opens a new voxel only at most ``voxel_max_uncertainty`` (the stricter one);
without uncertainties (ICP-only / FPFH modes) every point passes.

Local frame: the map stores float32 coordinates relative to ``origin`` (float64 world coordinates, a whole number
of voxels, so voxel boundaries stay where they are in the world), and its kernels compute there. ``update`` moves
the origin to the sensor (:meth:`recenter`) whenever the sensor is more than ``recenter_distance`` (default
``max_range``) from it, so stored coordinates stay within about twice ``max_range`` of the origin however far the
drive goes. Methods take and return world coordinates and ``T_world_sensor`` poses, except :meth:`icp_launcher`,
whose Gauss-Newton transform is the local pose (:meth:`local_pose`). Keys cover ±2²⁰ voxels around the origin:
inserting points beyond raises ``ValueError`` (an empty map first moves its origin to them); queries beyond find
nothing. ``docs/voxel_map.md`` has the rules.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Hashable
from typing import NamedTuple

import numpy as np
import torch
import warp as wp

from .. import _frame, _warp
from .._checks import (
    check_device,
    check_int,
    check_memory,
    check_number,
    check_points,
    check_positive,
    check_same_device,
    check_tensor,
    check_transform,
    check_vector3,
)
from .._limits import MAX_POINTS_PER_VOXEL
from ..kernels import voxel_map as K
from ..kernels import voxel_search
from . import gauss_newton
from .gauss_newton import DeviceGaussNewton, System, system_threads

LOAD_LIMIT = 0.5  # claimed slots (live + tombstones) per capacity before a rehash
HARD_LIMIT = 0.75  # claims are refused beyond this (the insert then grows the table and retries)
KEY_REACH = K.KEY_RANGE // 2 - 1  # voxels from the origin that inserted points may reach along an axis
VOXEL_BYTES = 40  # per table slot besides its points: key, count, flags, surfel point and normal
SPLIT_POINTS = 1 << 16  # sources up to this many points split their searches over a block a point; a larger one
# fills the GPU with a thread a point
_generations = itertools.count()  # buffer generations, unique in the process: the keys of captured launches


class Surfels(NamedTuple):
    """The map's surfels, ``[S, 3]`` each: points (float64 world coordinates) and unit normals (float32)."""

    points: torch.Tensor
    normals: torch.Tensor


def _position(position) -> np.ndarray:
    """``position`` as 3 finite float64 world coordinates within ``±COORDINATE_LIMIT``, or a clear error."""
    pos = np.array(check_vector3("position", position))
    if not (np.abs(pos) <= _frame.COORDINATE_LIMIT).all():
        raise ValueError(f"position must be within ±{_frame.COORDINATE_LIMIT:g} m, got {pos.tolist()}")
    return pos


def search_cache(m: int, device: torch.device) -> tuple[K.SearchCache, torch.Tensor]:
    """A search cache for ``m`` source points on ``device`` (``m = 0``: an empty cache, every search runs) and its
    key tensor, filled with -1 (no search yet; voxel keys are >= 0); the Warp views keep their tensors alive."""
    f32, vec = torch.float32, (m, 3)
    tensors = (torch.full((m,), -1, dtype=torch.int64, device=device), torch.empty(vec, dtype=f32, device=device),
               torch.empty(vec, dtype=f32, device=device), torch.empty(m, dtype=f32, device=device),
               torch.empty(m, dtype=torch.int32, device=device), torch.empty(m, dtype=f32, device=device))
    key, anchor, point, point_bound, surfel, surfel_bound = tensors
    cache = K.SearchCache()
    cache.key, cache.point_bound, cache.surfel, cache.surfel_bound = (
        _warp.to_warp(t) for t in (key, point_bound, surfel, surfel_bound))
    cache.anchor, cache.point = _warp.to_warp(anchor, wp.vec3), _warp.to_warp(point, wp.vec3)
    return cache, key


class InsertBuffers:
    """Device buffers of an insert's first pass (keys, a stable sort, one thread per voxel run), captured once per
    buffer size and table and replayed: the points, their count and uncertainties, the transform and the sensor's
    position (one staged copy), and the pass's outputs (moved points, keys, sorted keys and rows, refusals)."""

    def __init__(self, device: torch.device, n: int):
        d, w = torch.device(device), _warp.to_warp
        self.capacity = n
        self.points = torch.zeros((n, 3), dtype=torch.float32, device=d)
        self.uncertainty = torch.zeros(n, dtype=torch.float32, device=d)
        self._placement = _warp.Staged((20,), torch.float64, d)  # one copy: the transform, the position, the count
        placement = self._placement.tensor
        self.transform, self.position = placement[:16].view(1, 4, 4), placement[16:19].view(1, 3)
        self.count = _warp.count_slot(placement[19:])
        self._values = np.zeros(20)
        self.moved = torch.zeros((n, 3), dtype=torch.float32, device=d)
        self.keys = torch.zeros(n, dtype=torch.int64, device=d)
        self.sorted_keys = torch.zeros(2 * n, dtype=torch.int64, device=d)  # the radix sort's scratch: 2n
        self.rows = torch.zeros(2 * n, dtype=torch.int64, device=d)
        self.refused = torch.zeros(n, dtype=torch.int32, device=d)
        self.refusals = torch.zeros(1, dtype=torch.int32, device=d)
        self.view = {name: w(getattr(self, name)) for name in ("uncertainty", "count", "keys", "sorted_keys", "rows",
                                                                "refused", "refusals")}
        self.view.update(points=w(self.points, wp.vec3), moved=w(self.moved, wp.vec3),
                         transform=w(self.transform, wp.mat44d), no_uncertainty=w(torch.empty(0, device=d)),
                         position=w(self.position, wp.vec3d),
                         run_keys=w(self.sorted_keys[:n]), run_rows=w(self.rows[:n]))
        self.graphs: dict[tuple, wp.Graph] = {}  # by table generation, gating and what follows the insert

    def load(self, p32: torch.Tensor, uncertainty: torch.Tensor | None, transform: np.ndarray,
             position: np.ndarray | None) -> None:
        n = p32.shape[0]
        self.points[:n].copy_(p32)
        if uncertainty is not None:
            self.uncertainty[:n].copy_(uncertainty)
        values = self._values
        values[:16], values[16:19] = np.ravel(transform), 0.0 if position is None else position
        _warp.pack_count(values[19:], n)
        self._placement.write(values)


class ScanInputs:
    """The device buffers a scan-to-map system launch reads when it runs (the kernels' :class:`ScanSource` and, with
    ``cached``, its search cache; with ``split``, by default on CUDA, where a search's 27 voxels in one thread take
    27 memory latencies, each point's search is split over a block for sources of up to ``SPLIT_POINTS``): a
    Gauss-Newton loop captured over a launch replays on whatever :meth:`load` put there. They
    grow with the largest source loaded (new buffers, a new ``generation``)."""

    def __init__(self, device: torch.device, cached: bool = True, split: bool | None = None):
        self.device, self.cached = torch.device(device), cached
        self.split = self.device.type == "cuda" if split is None else split
        self._rules = _warp.Staged((2, 3), torch.float64, self.device)  # the pair rule, the support rule: one copy
        self._count = torch.zeros(1, dtype=torch.int32, device=self.device)
        self.no_cache = search_cache(0, self.device)[0]
        self._allocate(0)

    def _allocate(self, capacity: int) -> None:
        d, m = self.device, capacity if self.cached else 0
        self._points = torch.zeros((capacity, 3), dtype=torch.float32, device=d)
        self.source = K.ScanSource()
        self.source.points = _warp.to_warp(self._points, wp.vec3)
        self.source.count, self.source.rule = _warp.to_warp(self._count), _warp.to_warp(self._rules.tensor[0])
        self.support = K.ScanSource()  # the same points by the support rule
        self.support.points, self.support.count = self.source.points, self.source.count
        self.support.rule = _warp.to_warp(self._rules.tensor[1])
        self.cache, self._cache_keys = search_cache(m, d)
        self.generation = next(_generations)
        self._load: tuple[wp.array, wp.array, wp.Launch] | None = None  # load_rows' recorded launch, its rows

    @property
    def capacity(self) -> int:
        return self._points.shape[0]

    @property
    def split_searches(self) -> bool:
        """Whether a system launch splits each point's search over a block (``split``, up to ``SPLIT_POINTS``)."""
        return self.split and self.capacity <= SPLIT_POINTS

    def load(self, source: torch.Tensor, max_distance: float, kernel_scale: float, surfel_range: float,
             support_radius: float | None = None) -> None:
        """Sensor-frame float32 ``source`` ``[M, 3]``, the pair rule and the support rule (every range
        ``support_radius``; see :meth:`VoxelHashMap.icp_launcher`); the search cache starts empty. Unchecked."""
        m = source.shape[0]
        if m > self.capacity:
            self._allocate(max(m, self.capacity + self.capacity // 4))
        self._points[:m].copy_(source)
        self._count.fill_(m)
        self._set_rules(max_distance, kernel_scale, surfel_range, support_radius)
        if self.cached:
            self._cache_keys[:m].fill_(-1)  # no search yet (voxel keys are >= 0)

    def load_rows(self, rows: wp.array, count: wp.array, max_distance: float, kernel_scale: float,
                  surfel_range: float, support_radius: float | None = None) -> None:
        """As :meth:`load`, from device rows whose count the host has not read (``rows[:count[0]]``, ``wp.vec3``
        and a 1-element int32 ``wp.array``, e.g. :attr:`ScanPreprocessor.source_rows`): one launch, no read. Only
        the first :attr:`capacity` rows load: a larger source must be loaded again with :meth:`load`."""
        self._set_rules(max_distance, kernel_scale, surfel_range, support_radius)
        with _warp.scoped(self._count) as device:
            if self._load is None or self._load[0] is not rows or self._load[1] is not count:
                self._load = rows, count, wp.launch(K.load_source, max(self.capacity, 1), device=device,
                                                    record_cmd=True, inputs=[rows, count, self.source, self.cache])
            self._load[2].launch()

    def _set_rules(self, max_distance: float, kernel_scale: float, surfel_range: float,
                   support_radius: float | None) -> None:
        support = [0.0] * 3 if support_radius is None else [support_radius, support_radius**2, support_radius]
        self._rules.write([[max_distance, surfel_range**2, kernel_scale], support])


class SystemLaunch(NamedTuple):
    """A recorded system launch on a :class:`~.gauss_newton.DeviceGaussNewton`'s buffers, the ``key`` of the buffers
    it reads (equal keys: a captured loop over it can be replayed, see :meth:`~.gauss_newton.DeviceGaussNewton.run`)
    and the ``support`` launch: the same source by its support rule on the run's ``support_buffers``."""

    launch: Callable[[], None]
    key: Hashable
    support: Callable[[], None]


class MapNearest(NamedTuple):
    """Each query's nearest map point, ``point`` ``[M, 3]`` float64 world, at ``distance`` ``[M]`` float32 (``inf``
    and the origin where no point is near), and nearest surfel: ``surfel_point`` (float64 world), ``surfel_normal``
    (float32) ``[M, 3]`` and ``surfel_distance`` ``[M]`` (to the surfel's point; ``inf`` where none, with the origin
    and a zero normal)."""

    point: torch.Tensor
    distance: torch.Tensor
    surfel_point: torch.Tensor
    surfel_normal: torch.Tensor
    surfel_distance: torch.Tensor


class VoxelHashMap:
    """Voxel hash map on one device (``"cpu"`` or ``"cuda[:N]"``); points are stored as float32 coordinates
    relative to ``origin`` (see the module docstring).

    ``max_points_per_voxel`` is an int in ``[1, 1024]``; the table starts at ``initial_capacity`` slots (rounded
    up to a power of two) of ``40 + 12·max_points_per_voxel`` bytes each, at most ``MEMORY_LIMIT`` (2 GiB) in all,
    checked before allocating."""

    def __init__(
        self,
        voxel_size: float = 1.0,
        max_points_per_voxel: int = 20,
        max_range: float = 100.0,
        plane_tolerance: float = 0.05,
        min_point_distance: float | None = None,
        point_max_uncertainty: float = math.inf,
        voxel_max_uncertainty: float = math.inf,
        device: str | torch.device = "cpu",
        initial_capacity: int = 1 << 12,
        surfel_min_points: int = 6,
        recenter_distance: float | None = None,
    ):
        self.voxel_size = check_positive("voxel_size", voxel_size)
        self.max_points_per_voxel = check_int("max_points_per_voxel", max_points_per_voxel, 1, MAX_POINTS_PER_VOXEL)
        self.max_range = check_positive("max_range", max_range)
        self.recenter_distance = (self.max_range if recenter_distance is None
                                  else check_positive("recenter_distance", recenter_distance))
        if 2 * (self.max_range + self.recenter_distance) >= K.KEY_RANGE * self.voxel_size:
            raise ValueError(f"max_range + recenter_distance must stay below 2^20 voxels (the keys' range around "
                             f"the origin), got {self.max_range} + {self.recenter_distance} m at voxel_size "
                             f"{self.voxel_size}")
        self.plane_tolerance = check_positive("plane_tolerance", plane_tolerance)
        self.surfel_min_points = check_positive("surfel_min_points", surfel_min_points, integer=True)
        if self.surfel_min_points < 3:
            raise ValueError(f"surfel_min_points must be >= 3 (a plane needs three points), got {surfel_min_points}")
        if min_point_distance is None:
            min_point_distance = math.sqrt(self.voxel_size**2 / self.max_points_per_voxel)
        self.min_point_distance = check_number("min_point_distance", min_point_distance, 0.0, math.inf)
        self.point_max_uncertainty = check_number("point_max_uncertainty", point_max_uncertainty, -math.inf, math.inf)
        self.voxel_max_uncertainty = check_number("voxel_max_uncertainty", voxel_max_uncertainty, -math.inf, math.inf)
        self.device = check_device("device", device)
        initial_capacity = check_positive("initial_capacity", initial_capacity, integer=True)
        self._initial_capacity = 1 << max(4, (initial_capacity - 1).bit_length())
        self._check_table_memory(self._initial_capacity, f"max_points_per_voxel={self.max_points_per_voxel}, "
                                                         f"initial_capacity={initial_capacity}")
        self._evaluation: tuple[DeviceGaussNewton, ScanInputs] | None = None  # buffers of one-off icp_system calls
        self._insert_buffers: InsertBuffers | None = None
        self.clear()

    # -- storage -------------------------------------------------------------------------------------------
    def _check_table_memory(self, capacity: int, cause: str) -> None:
        """Refuse, before allocating, a table of ``capacity`` slots over ``MEMORY_LIMIT``."""
        check_memory(f"a table of {capacity} voxels of {self.max_points_per_voxel} points",
                     capacity * (VOXEL_BYTES + 12 * self.max_points_per_voxel), cause)

    def _allocate(self, capacity: int) -> dict[str, torch.Tensor]:
        d = self.device
        return {
            "keys": torch.full((capacity,), -1, dtype=torch.int64, device=d),
            "counts": torch.zeros(capacity, dtype=torch.int32, device=d),
            "flags": torch.zeros(capacity, dtype=torch.int32, device=d),
            "slots": torch.zeros((capacity, self.max_points_per_voxel, 3), dtype=torch.float32, device=d),
            "surfel_points": torch.zeros((capacity, 3), dtype=torch.float32, device=d),
            "surfel_normals": torch.zeros((capacity, 3), dtype=torch.float32, device=d),
            "used": torch.zeros(1, dtype=torch.int32, device=d),
        }

    @staticmethod
    def _warp_table(t: dict[str, torch.Tensor]) -> K.VoxelTable:
        """The kernels' view of ``t`` (zero-copy; its arrays keep the tensors alive)."""
        table = K.VoxelTable()
        table.keys, table.counts, table.flags, table.used = (
            _warp.to_warp(t[k]) for k in ("keys", "counts", "flags", "used"))
        table.slots, table.surfel_points, table.surfel_normals = (
            _warp.to_warp(t[k], wp.vec3) for k in ("slots", "surfel_points", "surfel_normals"))
        return table

    def _set_table(self, t: dict[str, torch.Tensor]) -> None:
        self._t, self._table, self._generation = t, self._warp_table(t), next(_generations)
        self._launches: dict[int, tuple[DeviceGaussNewton, SystemLaunch]] = {}  # on this table, by inputs

    def clear(self) -> None:
        """Drop every voxel; the origin returns to the world origin."""
        self.origin = np.zeros(3)
        self._set_table(self._allocate(self._initial_capacity))
        self._used_bound = 0  # at least the table's claimed slots, known without a read (see _insert)

    def local_pose(self, pose: np.ndarray) -> np.ndarray:
        """``T_world_sensor`` as the pose in the map's local frame (``origin`` subtracted)."""
        return _frame.translation(-self.origin) @ pose

    def world_pose(self, pose: np.ndarray) -> np.ndarray:
        """The inverse of :meth:`local_pose`."""
        return _frame.translation(self.origin) @ pose

    @property
    def capacity(self) -> int:
        return self._t["keys"].shape[0]

    def _rehash(self, capacity: int, shift: tuple[int, int, int] = (0, 0, 0)) -> None:
        """Move the voxels into a fresh table of ``capacity`` slots, moved by ``−shift`` voxels."""
        self._check_table_memory(capacity, "the map's contents")
        new = self._allocate(capacity)
        lost = torch.zeros(1, dtype=torch.int32, device=self.device)
        with _warp.scoped(new["keys"]) as device:
            wp.launch(K.rehash, self.capacity, device=device,
                      inputs=[self._table, self._warp_table(new), wp.vec3l(*shift), wp.float64(self.voxel_size),
                              _warp.to_warp(lost)])
        if int(lost.item()):  # unreachable while capacity holds the live voxels: a broken invariant, not bad input
            raise RuntimeError(f"rehash into {capacity} slots lost {int(lost.item())} voxels")
        self._set_table(new)

    def recenter(self, position) -> None:
        """Move the local origin to the voxel corner nearest ``position`` (3 world floats): every voxel's key and
        points are re-expressed there (a rehash). The map's contents in world coordinates do not change (up to float32
        rounding of the moved coordinates), except voxels that leave the keys' range, which are dropped."""
        pos = _position(position)
        shift = np.round((pos - self.origin) / self.voxel_size)
        if shift.any():
            self._rehash(self.capacity, tuple(int(v) for v in shift))
            self.origin = self.origin + shift * self.voxel_size

    def _grow_for(self, live: int, at_least: int = 0) -> None:
        """Rehash into the smallest power-of-two table, of at least ``at_least`` slots, that holds ``live`` voxels
        under the load limit (the memory limit is checked first)."""
        self._rehash(max(self.capacity, at_least, 1 << max(4, math.ceil(math.log2(live / LOAD_LIMIT + 1)))))

    # -- updates -------------------------------------------------------------------------------------------
    def _check(self, name: str, points: torch.Tensor) -> torch.Tensor:
        check_points(name, points)
        if points.device.type != self.device.type or (
            self.device.index is not None and points.device.index not in (None, self.device.index)
        ):
            raise ValueError(f"{name} is on {points.device} but the map is on {self.device}")
        return points

    def _check_insert(self, points: torch.Tensor, uncertainty: torch.Tensor | None) -> None:
        self._check("points", points)
        if uncertainty is not None:
            check_tensor("uncertainty", uncertainty, ndim=1)
            check_same_device(points=points, uncertainty=uncertainty)
            if uncertainty.shape[0] != points.shape[0]:
                raise ValueError(f"uncertainty has {uncertainty.shape[0]} rows but points has {points.shape[0]}")

    def insert(self, points: torch.Tensor, uncertainty: torch.Tensor | None = None) -> None:
        """Add world points ``[N, 3]`` (float32/float64, on the map's device), optionally gated by per-point
        uncertainties ``[N]`` (see the module docstring); then fit surfels in voxels that became full. Points
        beyond the keys' range (±2²⁰ voxels around ``origin``) raise ``ValueError``, except into an empty map, which
        first moves its origin to the middle of the points (:meth:`recenter`), e.g. for georeferenced clouds."""
        self._check_insert(points, uncertainty)
        if points.shape[0]:
            lo, hi = _frame.bounds(points, "points")
            reach = self._reach(lo, hi)
            if reach >= KEY_REACH and self.empty:
                self.recenter(_frame.centre(lo, hi))
                reach = self._reach(lo, hi)
            if reach >= KEY_REACH:
                raise ValueError(f"points lie {reach * self.voxel_size:g} m from the map's origin "
                                 f"{self.origin.tolist()}: beyond the keys' range of ±2^20 voxels (recenter the map "
                                 "first)")
        self._insert(_frame.local(points, self.origin), uncertainty, np.eye(4))

    def _reach(self, lo: list[float], hi: list[float]) -> float:
        """How many voxels the box ``[lo, hi]`` (world) reaches from the origin along any axis."""
        return float(np.maximum(np.abs(np.subtract(lo, self.origin)), np.abs(np.subtract(hi, self.origin))).max()
                     / self.voxel_size)

    def insert_moved(self, points: torch.Tensor, uncertainty: torch.Tensor | None = None,
                     transform: np.ndarray | None = None, later: bool = False,
                     remove_far_from: np.ndarray | None = None) -> None:
        """Unchecked core of :meth:`insert` (the pipeline's hot path): float32-safe ``points`` (e.g. sensor frame)
        moved by ``transform`` (4×4 ``T_world_sensor``, default identity); ``later`` and ``remove_far_from`` (a
        world position: :meth:`remove_far` after the insert): see :meth:`_insert`."""
        T = np.eye(4) if transform is None else np.asarray(transform, dtype=np.float64)
        far = None if remove_far_from is None else np.asarray(remove_far_from, dtype=np.float64) - self.origin
        self._insert(points.float().contiguous(), uncertainty, self.local_pose(T), later, far)

    def _insert(self, p32: torch.Tensor, uncertainty: torch.Tensor | None, transform: np.ndarray,
                later: bool = False, far: np.ndarray | None = None) -> None:
        """Insert float32 ``p32`` moved by ``transform`` into the local frame: keys per point, a stable sort by key,
        then one thread per voxel adds its points in point order (the contents do not depend on the schedule). The
        surfel fit follows, then, with ``far`` (a local position), the removal of voxels beyond range of it. The
        first pass, and where no claim can be refused the fit and the removal too, is a replayed graph.

        The host keeps a bound on the claimed slots (the last count it learnt, plus a slot per point inserted since).
        An insert no larger than the table first makes room for each of its points to open a voxel below the hard
        limit (growing for the live voxels and the points when the exact count leaves too little: BatchVoxelMap's
        rule), so no claim can be refused and the pass reads nothing back. A larger one reads its refusals and
        retries them in a table at least twice as large. The load check (:meth:`_check_load`) follows at once, or
        with ``later`` (the odometry, which reads the count with its next Gauss-Newton result, :meth:`note_claims`)
        at that read or the next insert. The contents are the same whichever way: only the table's layout differs."""
        n = p32.shape[0]
        if n:
            self._check_load()
            room = self._room_for(n)
            self._launch_first_pass(p32, uncertainty, transform, far if room else None, room)
            if room:
                self._used_bound += n
                if not later:
                    self._check_load()
                return
            buffers = self._insert_buffers  # claims may be refused: read them, retry those points in a grown table
            refusals, used = _warp.to_host(torch.cat([buffers.refusals, self._t["used"]]))[0].tolist()
            if refusals:
                order = torch.nonzero(buffers.refused[:n], as_tuple=True)[0]  # in point order
                used = self._retry(order, buffers.keys[:n], buffers.moved[:n], uncertainty)
            self.note_claims(used)
        self._fit_surfels()
        if far is not None:
            self._remove_far(far)

    def _room_for(self, n: int) -> bool:
        """Whether each of ``n`` more points can open a voxel below the hard limit, after growing the table for them
        where ``n`` is no larger than it (a read of the count where the bound is not enough, and at a growth)."""
        room = int(HARD_LIMIT * self.capacity)
        if self._used_bound + n <= room:
            return True
        self._used_bound = int(self._t["used"][0])
        if self._used_bound + n > room and n <= self.capacity:
            self._grow_for_live(n)
        return self._used_bound + n <= int(HARD_LIMIT * self.capacity)

    @property
    def claims(self) -> torch.Tensor:
        """The table's claimed slots (live voxels and tombstones), a 1-element int32 tensor on the device: for a
        caller to read along with its own values and pass to :meth:`note_claims`."""
        return self._t["used"]

    def note_claims(self, claims: int) -> None:
        """The claimed slots of the current table, read by the caller since the last change (:attr:`claims`): the
        host's bound becomes exact, and a table past the load limit grows."""
        self._used_bound = int(claims)
        self._check_load()

    def _check_load(self) -> None:
        """Grow a table whose claims may be past the load limit (read when the bound alone cannot tell)."""
        if self._used_bound > LOAD_LIMIT * self.capacity:
            self._used_bound = int(self._t["used"][0])
            if self._used_bound > LOAD_LIMIT * self.capacity:
                self._grow_for_live()

    def _grow_for_live(self, more: int = 0) -> None:
        """:meth:`_grow_for` the live voxels (a read) and ``more``; the bound becomes exact: a rehash claims a slot
        per live voxel."""
        live = self.num_voxels
        self._grow_for(live + more)
        self._used_bound = live

    def _rule(self) -> K.InsertRule:
        rule = K.InsertRule()
        rule.point_max_uncertainty, rule.voxel_max_uncertainty = self.point_max_uncertainty, self.voxel_max_uncertainty
        rule.min_distance2 = self.min_point_distance**2
        rule.max_used = int(HARD_LIMIT * self.capacity)
        return rule

    def _launch_first_pass(self, p32: torch.Tensor, uncertainty: torch.Tensor | None, transform: np.ndarray,
                           far: np.ndarray | None, fit: bool) -> None:
        """The captured first pass over ``n`` points (its refusals in the insert buffers), then with ``fit`` the
        surfel fit and with ``far`` the removal of voxels beyond range of it (a local position)."""
        n = p32.shape[0]
        capacity = 0 if self._insert_buffers is None else self._insert_buffers.capacity
        if capacity < n:
            self._insert_buffers = InsertBuffers(self.device, max(n, 2 * capacity))
        buffers = self._insert_buffers
        buffers.load(p32, uncertainty, transform, far)
        variant = (uncertainty is not None, fit, far is not None)
        with _warp.scoped(buffers.count) as device:
            graph = buffers.graphs.get((self._generation, *variant))
            if graph is None:
                graph = _warp.capture(device, lambda: self._record_first_pass(device, *variant), (K,))
                buffers.graphs = {(self._generation, *variant): graph,
                                  **{k: g for k, g in buffers.graphs.items() if k[0] == self._generation}}
            wp.capture_launch(graph)

    def _record_first_pass(self, device: str, gated: bool, fit: bool, remove: bool) -> None:
        b = self._insert_buffers
        v, m = b.view, b.capacity
        u = v["uncertainty"] if gated else v["no_uncertainty"]
        v["refused"].zero_()
        v["refusals"].zero_()
        rule = self._rule()
        wp.launch(K.insert_keys, m, device=device, inputs=[v["points"], v["count"], u, v["transform"],
                                                           wp.float64(self.voxel_size), rule, v["moved"], v["keys"]])
        wp.copy(v["sorted_keys"], v["keys"], count=m)
        wp.launch(K.iota, m, device=device, inputs=[v["rows"]])
        wp.utils.radix_sort_pairs(v["sorted_keys"], v["rows"], m)
        wp.launch(K.insert_runs, m, device=device, inputs=[v["run_keys"], v["run_rows"], v["moved"], u, self._table,
                                                           rule, v["refused"], v["refusals"]])
        if fit:
            self._launch_fit_surfels(device)
        if remove:
            self._launch_remove_far(device, v["position"])

    def _retry(self, order: torch.Tensor, keys: torch.Tensor, moved: torch.Tensor,
               uncertainty: torch.Tensor | None) -> int:
        """Insert the refused points ``order`` (in point order) again, each pass into a table at least twice as large
        (bounded by the memory limit); the claimed slots after the last."""
        u32 = torch.empty(0, device=self.device) if uncertainty is None else uncertainty.float().contiguous()
        n = keys.shape[0]
        with _warp.scoped(keys) as device:
            while order.numel():
                self._grow_for(self.num_voxels + order.numel(), 2 * self.capacity)
                sorted_keys, rows = torch.sort(keys[order], stable=True)
                order = order[rows]
                refused = torch.zeros(n, dtype=torch.int32, device=self.device)
                wp.launch(K.insert_runs, order.numel(), device=device,
                          inputs=[_warp.to_warp(sorted_keys), _warp.to_warp(order), _warp.to_warp(moved, wp.vec3),
                                  _warp.to_warp(u32), self._table, self._rule(), _warp.to_warp(refused),
                                  _warp.to_warp(torch.zeros(1, dtype=torch.int32, device=self.device))])
                order = torch.nonzero(refused, as_tuple=True)[0]
        return int(self._t["used"].item())

    def _fit_surfels(self) -> None:
        with _warp.scoped(self._t["keys"]) as device:
            self._launch_fit_surfels(device)

    def _launch_fit_surfels(self, device: str) -> None:
        wp.launch(K.fit_surfels, self.capacity, device=device,
                  inputs=[self._table, self.surfel_min_points, wp.float64(self.plane_tolerance),
                          wp.float64((0.1 * self.voxel_size) ** 2)])

    def remove_far(self, position) -> None:
        """Drop every voxel whose centre is farther than ``max_range`` from ``position`` (3 world floats)."""
        self._remove_far(_position(position) - self.origin)

    def _remove_far(self, local: np.ndarray) -> None:
        with _warp.scoped(self._t["keys"]) as device:
            self._launch_remove_far(device, _warp.to_warp(_warp.to_device(local[None], torch.float64, self.device),
                                                          wp.vec3d))

    def _launch_remove_far(self, device: str, position: wp.array) -> None:
        wp.launch(K.remove_far, self.capacity, device=device,
                  inputs=[self._table, wp.float64(self.voxel_size), position, wp.float64(self.max_range)])

    def update(self, points: torch.Tensor, pose: np.ndarray, uncertainty: torch.Tensor | None = None) -> None:
        """KISS-ICP's map update: :meth:`recenter` on the sensor when it is more than ``recenter_distance`` from the
        origin, insert sensor-frame ``points`` moved by ``pose`` (4×4 ``T_world_sensor``), then drop voxels beyond
        ``max_range`` of the sensor position. Checked as :meth:`insert`; ``pose`` a rigid 4×4."""
        self._check_insert(points, uncertainty)
        self.integrate(points, check_transform("pose", pose), uncertainty)

    def integrate(self, points: torch.Tensor, pose: np.ndarray, uncertainty: torch.Tensor | None = None,
                  later: bool = False) -> None:
        """Unchecked core of :meth:`update` (the pipeline's hot path): integrate a sweep into the map; ``later``:
        the load check waits for :meth:`note_claims` (see :meth:`_insert`)."""
        if np.linalg.norm(pose[:3, 3] - self.origin) > self.recenter_distance:
            self.recenter(pose[:3, 3])
        if points.shape[0]:
            self.insert_moved(points, uncertainty, pose, later, remove_far_from=pose[:3, 3])
        else:
            self.remove_far(pose[:3, 3])

    # -- queries -------------------------------------------------------------------------------------------
    def nearest(self, queries: torch.Tensor) -> MapNearest:
        """Nearest map point and nearest surfel among the 27 voxels around each query.

        Args:
            queries: ``[M, 3]`` float32/float64 world points on the map's device.

        Returns:
            :class:`MapNearest` of tensors on the map's device.
        """
        self._check("queries", queries)
        m = queries.shape[0]
        if m:
            _frame.bounds(queries, "queries")
        q32 = _frame.local(queries, self.origin)
        out = {k: torch.zeros((m, 3), dtype=torch.float32, device=self.device)
               for k in ("point", "surfel_point", "surfel_normal")}
        d2 = torch.full((m,), math.inf, device=self.device)
        sd2 = torch.full((m,), math.inf, device=self.device)
        if m:
            with _warp.scoped(q32) as device:
                wp.launch(K.nearest, m, device=device,
                          inputs=[_warp.to_warp(q32, wp.vec3), wp.float64(self.voxel_size), self._table,
                                  _warp.to_warp(out["point"], wp.vec3),
                                  _warp.to_warp(d2), _warp.to_warp(out["surfel_point"], wp.vec3),
                                  _warp.to_warp(out["surfel_normal"], wp.vec3), _warp.to_warp(sd2)])
        return MapNearest(self._world(out["point"]), d2.sqrt(), self._world(out["surfel_point"]),
                          out["surfel_normal"], sd2.sqrt())

    def _world(self, local: torch.Tensor) -> torch.Tensor:
        """Local float32 coordinates as float64 world coordinates."""
        return local.double() + _warp.to_device(self.origin, torch.float64, local.device)

    def icp_launcher(self, inputs: ScanInputs, gn: DeviceGaussNewton) -> SystemLaunch:
        """A recorded scan-to-map system launch (see :func:`kdd_warp.kernels.voxel_map.icp_system`) over ``inputs``
        on ``gn``'s buffers, for :meth:`DeviceGaussNewton.run` from a :meth:`local_pose` (its transform is the local
        ``T``: bring it back with :meth:`world_pose`). It pairs the sensor-frame source that ``inputs`` holds within
        its ``max_distance`` (metres; plane pairs on surfels within ``surfel_range``) weighted by Geman-McClure with
        ``κ = kernel_scale`` (m², ``docs/icp.md``); a cached ``inputs`` skips the searches it proves unchanged (the
        map must not change between its :meth:`ScanInputs.load` and the launches). Valid until the table is rebuilt
        (growth, :meth:`recenter`): its key changes then. Its ``support`` launch counts the pairs by the support rule
        that :meth:`ScanInputs.load` set (as :meth:`support`'s) at the run's transform. Unchecked (hot path)."""
        known = self._launches.get(inputs.generation)
        if known is not None and known[0] is gn:
            return known[1]
        with _warp.scoped(inputs._count) as device:
            launch, support = (self._system_launch(device, inputs, source, cache, run).launch
                               for source, cache, run in ((inputs.source, inputs.cache, gn.buffers),
                                                          (inputs.support, inputs.no_cache, gn.support_buffers)))
        system = SystemLaunch(launch, (self._generation, inputs.generation, id(gn)), support)
        self._launches[inputs.generation] = gn, system
        return system

    def _system_launch(self, device: str, inputs: ScanInputs, source: K.ScanSource, cache: K.SearchCache,
                       run) -> wp.Launch:
        """The recorded launch of one scan-to-map system of ``source`` (one of ``inputs``' rules) on ``run``: a block
        a point where ``inputs`` split their searches (``voxel_search.split_system``), else a thread a point
        (``icp_system``)."""
        voxel = wp.float64(self.voxel_size)
        if inputs.split_searches:
            return wp.launch_tiled(voxel_search.split_system, dim=[max(inputs.capacity, 1)], device=device,
                                   record_cmd=True, inputs=[source, voxel, self._table, cache, run],
                                   block_dim=voxel_search.BLOCK_DIM)
        threads = system_threads(max(inputs.capacity, 1), device)
        return wp.launch(K.icp_system, threads, device=device, record_cmd=True,
                         inputs=[source, voxel, self._table, cache, threads, run],
                         block_dim=gauss_newton.SYSTEM_BLOCK_DIM)

    def icp_system(self, source: torch.Tensor, transform: np.ndarray, max_distance: float, kernel_scale: float,
                   surfel_range: float) -> System:
        """The scan-to-map Gauss-Newton system at ``transform`` (``T_world_sensor``), once: a
        :class:`~.gauss_newton.System` ``(H, g, chi2, pairs)`` (see :meth:`icp_launcher`; twists about
        the local origin). Unchecked."""
        if self._evaluation is None:
            self._evaluation = DeviceGaussNewton(self.device), ScanInputs(self.device, cached=False)
        gn, inputs = self._evaluation
        inputs.load(source, max_distance, kernel_scale, surfel_range)
        return gn.evaluate(self.icp_launcher(inputs, gn).launch, self.local_pose(transform))

    def support(self, source: torch.Tensor, transform: np.ndarray, radius: float) -> int:
        """How many points of sensor-frame ``source`` have a map point (or, within ``radius`` of a surfel, its
        plane) within ``radius`` at ``transform`` (``T_world_sensor``): the pairs of :meth:`icp_system` with every
        range ``radius``. Unchecked."""
        return self.icp_system(source, transform, radius, radius, radius).pairs

    # -- contents ------------------------------------------------------------------------------------------
    def _live(self) -> torch.Tensor:
        return self._t["keys"] >= 0

    @property
    def num_voxels(self) -> int:
        return int(self._live().sum())

    @property
    def num_surfels(self) -> int:
        return int(((self._t["flags"] & int(K.SURFEL)) != 0).sum())

    @property
    def num_points(self) -> int:
        return int(self._t["counts"].sum())

    @property
    def empty(self) -> bool:
        return self.num_voxels == 0

    def points(self) -> torch.Tensor:
        """All stored points ``[P, 3]`` float64 world coordinates (surfel voxels excluded), on the map's device."""
        t = self._t
        j = torch.arange(self.max_points_per_voxel, device=self.device)
        return self._world(t["slots"][j[None, :] < t["counts"][:, None]])

    def surfels(self) -> Surfels:
        """The surfels' points and normals (:class:`Surfels`)."""
        rows = (self._t["flags"] & int(K.SURFEL)) != 0
        return Surfels(self._world(self._t["surfel_points"][rows]), self._t["surfel_normals"][rows])

    def memory_bytes(self) -> int:
        """float32-equivalent storage: points × 12 + surfels × 24 + index (live voxels × 12: int64 key, int32
        count and flags)."""
        return self.num_points * 12 + self.num_surfels * 24 + self.num_voxels * 12
