"""A synthetic LiDAR sequence: a procedural street scene ray-cast by a spinning multi-beam sensor.

The scene is one triangle mesh: a road with kerbs and sidewalks, undulating terrain, buildings, poles,
trees, parked cars and bush-like clutter, laid out along a smooth vehicle trajectory (bounded heading,
so the path never loops back onto the scene). Scans are cast with Warp's mesh BVH
(:func:`kdd_warp.ops.raycast.cast_sweep`) by a spinning sensor with the ring elevations of a :data:`SENSORS` entry
(HDL-64E by default: 64 rings from +2° to −24.9°), clockwise rotation starting behind the vehicle.
Column ``j`` of ``n_azimuth`` fires at the normalised sweep time ``(j + 1) / n_azimuth`` (1 = end of the
sweep = the frame's pose); with motion distortion each column is cast from the trajectory pose at its own
time, as a real sensor on a moving car. Street width, building setback and sensor height are parameters. Everything is
deterministic for a seed, and different seeds give different scenes and trajectories.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .. import _warp
from .._checks import check_positive
from ..kernels import raycast as raycast_kernels
from ..ops import raycast
from ..ops.raycast import build_mesh, cast_sweep
from .frame import Frame
from .io import write_bin, write_calib, write_kitti_poses

if TYPE_CHECKING:
    from warp import Mesh

HDL64_ELEVATIONS_DEG = np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.87, -24.9, 32)])
SENSORS = {  # ring elevations (degrees) of common spinning LiDARs, evenly spaced where the datasheet says so
    "hdl64": HDL64_ELEVATIONS_DEG,
    "hdl32": np.linspace(10.67, -30.67, 32),
    "vlp16": np.linspace(15.0, -15.0, 16),
    "os1-64": np.linspace(16.6, -16.6, 64),
}
SENSOR_HEIGHT = 1.73
ROAD_HALF_WIDTH = 7.0
BUILDING_SETBACK = (4.0, 12.0)
MIN_PARKING_HALF_WIDTH = 3.5  # narrower roads (alleys) have no parked cars
ALBEDO = {"road": 0.15, "sidewalk": 0.3, "terrain": 0.25, "building": 0.45, "pole": 0.6, "car": 0.8,
          "tree": 0.35, "bush": 0.3}
MATERIALS = tuple(ALBEDO)  # a scan's ``material`` labels index this tuple
GROUND = tuple(MATERIALS.index(m) for m in ("road", "sidewalk", "terrain"))  # the ground's material labels


@dataclass(frozen=True)
class FastTurns:
    """Sharp turns added to a drive's heading: each turns at a constant yaw rate for a whole number of sweeps and
    starts and stops at a sweep boundary, so the sweep a turn starts on and the sweep after it ends are where a
    constant-velocity prediction is off by a whole sweep's turn.

    Args:
        degrees_per_sweep: range of a turn's yaw change per sweep (degrees, drawn per turn); the drive's own slow
            heading change (under 1.5° a sweep at 10 Hz) adds to it.
        sweeps: range of the sweeps a turn lasts (drawn per turn).
        gap: range of the straight sweeps before each turn (the first turn's counted from frame 0).

    Each turn turns back toward the drive's base heading (left or right at random when on it), so the heading
    stays within one turn of it and the path goes on in one general direction.
    """

    degrees_per_sweep: tuple[float, float] = (22.0, 28.0)
    sweeps: tuple[int, int] = (2, 3)
    gap: tuple[int, int] = (6, 10)

    def __post_init__(self):
        low, high = _check_range("degrees_per_sweep", self.degrees_per_sweep, integer=False)
        if high > 45.0:
            raise ValueError(f"degrees_per_sweep must be at most 45 (a sweep's turn), got {self.degrees_per_sweep}")
        _check_range("sweeps", self.sweeps, integer=True)
        _check_range("gap", self.gap, integer=True)
        if high * self.sweeps[1] >= 90.0:
            raise ValueError(f"degrees_per_sweep × sweeps must stay below 90° (a turn of {self.sweeps[1]} sweeps at "
                             f"{high}° each would turn the path back onto the scene)")

    def schedule(self, rng: np.random.Generator, n_frames: int, rate_hz: float) -> np.ndarray:
        """``[K, 3]`` float64 turns over sweeps ``0 … n_frames - 1``: start time (s), end time (s), yaw rate
        (rad/s)."""
        turns, offset, sweep = [], 0.0, 0
        while True:
            sweep += int(rng.integers(self.gap[0], self.gap[1] + 1))
            length = int(rng.integers(self.sweeps[0], self.sweeps[1] + 1))
            if sweep + length > n_frames:
                break
            step = math.radians(rng.uniform(*self.degrees_per_sweep))
            sign = -math.copysign(1.0, offset) if abs(offset) > 1e-9 else rng.choice([-1.0, 1.0])
            turns.append((sweep / rate_hz, (sweep + length) / rate_hz, sign * step * rate_hz))
            offset += sign * step * length
            sweep += length
        return np.array(turns, dtype=np.float64).reshape(-1, 3)


def _check_range(name: str, value, integer: bool) -> tuple:
    """A ``(low, high)`` pair of positive numbers (ints when ``integer``) with ``low <= high``."""
    if not isinstance(value, tuple) or len(value) != 2:
        raise TypeError(f"{name} must be a (low, high) tuple, got {value!r}")
    low, high = (check_positive(name, v, integer=integer) for v in value)
    if low > high:
        raise ValueError(f"{name} must have low <= high, got {value}")
    return low, high


class Trajectory:
    """A smooth planar drive with small pitch/roll/height oscillations, ``T_world_lidar`` at any time.

    Heading is a sum of two sinusoids (bounded, so the path goes on in one general direction), plus the sharp
    ``turns`` (``[K, 3]``: start and end time (s), yaw rate (rad/s); :meth:`FastTurns.schedule`) if any; speed
    oscillates ±15 % around ``speed``. Positions are integrated on a 5 ms grid and interpolated.
    """

    def __init__(self, rng: np.random.Generator, speed: float, t0: float, t1: float,
                 sensor_height: float = SENSOR_HEIGHT, turns: np.ndarray | None = None):
        self.sensor_height = sensor_height
        self.turns = np.zeros((0, 3)) if turns is None else np.asarray(turns, dtype=np.float64).reshape(-1, 3)
        self.heading_amp = rng.uniform([0.25, 0.08], [0.6, 0.2])
        self.heading_freq = 2 * np.pi / rng.uniform([30.0, 10.0], [60.0, 20.0])
        self.phases = rng.uniform(0, 2 * np.pi, size=6)
        self.speed = speed
        self.grid = np.arange(t0, t1 + 0.005, 0.005)
        heading = self.heading(self.grid)
        v = speed * (1 + 0.15 * np.sin(2 * np.pi * self.grid / 17.0 + self.phases[2]))
        velocity = v[:, None] * _unit(heading)
        step = np.diff(self.grid)[:, None] * 0.5 * (velocity[1:] + velocity[:-1])
        xy = np.vstack([[0.0, 0.0], np.cumsum(step, axis=0)])
        self.xy = xy - xy[np.searchsorted(self.grid, 0.0)]

    def heading(self, t: np.ndarray) -> np.ndarray:
        a, w, p = self.heading_amp, self.heading_freq, self.phases
        base = a[0] * np.sin(w[0] * t + p[0]) + a[1] * np.sin(w[1] * t + p[1])
        if not self.turns.shape[0]:
            return base
        start, end, rate = self.turns.T
        turned = np.clip(np.asarray(t)[..., None] - start, 0.0, end - start) * rate
        return base + turned.sum(axis=-1)

    def position_xy(self, t: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(t, self.grid, self.xy[:, 0]), np.interp(t, self.grid, self.xy[:, 1])], axis=-1)

    def poses(self, t: np.ndarray) -> np.ndarray:
        """``[T, 4, 4]`` float64 ``T_world_lidar`` at times ``t`` (seconds)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        p = self.phases
        yaw = self.heading(t)
        pitch = 0.008 * np.sin(2 * np.pi * t / 3.1 + p[3])
        roll = 0.006 * np.sin(2 * np.pi * t / 2.3 + p[4])
        out = np.tile(np.eye(4), (t.shape[0], 1, 1))
        out[:, :3, :3] = _rot_z(yaw) @ _rot_y(pitch) @ _rot_x(roll)
        out[:, :2, 3] = self.position_xy(t)
        out[:, 2, 3] = self.sensor_height + 0.03 * np.sin(2 * np.pi * t / 1.7 + p[5])
        return out


@dataclass
class _MeshBuilder:
    vertices: list = field(default_factory=list)
    faces: list = field(default_factory=list)
    materials: list = field(default_factory=list)
    count: int = 0

    def add(self, vertices: np.ndarray, faces: np.ndarray, material: str | np.ndarray) -> None:
        """Append a part; ``material`` names a :data:`MATERIALS` entry or gives per-face indices into it."""
        self.vertices.append(np.asarray(vertices, dtype=np.float64))
        self.faces.append(np.asarray(faces, dtype=np.int64) + self.count)
        self.materials.append(np.full(len(faces), MATERIALS.index(material)) if isinstance(material, str)
                              else np.asarray(material))
        self.count += len(vertices)


class SyntheticScene:
    """A procedural street scene around a trajectory that covers ``n_frames`` sweeps.

    Args:
        seed: seeds the layout, the trajectory and the objects.
        n_frames: sweeps the scene must cover (the mesh extends ``max_range`` beyond both ends).
        speed: mean vehicle speed (m/s); ``rate_hz``: sweeps per second.
        max_range: sensor range (m); sensor_height: mean height of the sensor over the road (m).
        road_half_width: half the road's width (m); building_setback: range of the buildings' distance
            from the road's edge (m), small for narrow streets.
        fast_turns: sharp turns (:class:`FastTurns`) over the ``n_frames`` sweeps, drawn from a random stream of
            their own (the base drive is the seed's either way); None: the smooth drive alone.

    Attributes: ``trajectory`` (:class:`Trajectory`), ``vertices`` ``[V, 3]`` float32, ``faces``
    ``[F, 3]`` int32, ``materials`` ``[F]`` int8 per-face :data:`MATERIALS` index and ``albedo`` ``[F]`` float32
    per-face reflectance.
    """

    def __init__(self, seed: int = 0, n_frames: int = 30, speed: float = 10.0, rate_hz: float = 10.0,
                 max_range: float = 120.0, sensor_height: float = SENSOR_HEIGHT,
                 road_half_width: float = ROAD_HALF_WIDTH, building_setback: tuple[float, float] = BUILDING_SETBACK,
                 fast_turns: FastTurns | None = None):
        if fast_turns is not None and not isinstance(fast_turns, FastTurns):
            raise TypeError(f"fast_turns must be a FastTurns or None, got {type(fast_turns).__name__}")
        self.seed, self.n_frames, self.rate_hz, self.max_range = seed, n_frames, rate_hz, max_range
        self.road_half_width, self.building_setback = road_half_width, building_setback
        rng = np.random.default_rng(seed)
        margin = (max_range + 10.0) / speed
        self.t_min, self.t_max = -margin, n_frames / rate_hz + margin
        turns = None
        if fast_turns is not None:
            turns = fast_turns.schedule(np.random.default_rng((seed, 1)), check_positive("n_frames", n_frames,
                                                                                         integer=True), rate_hz)
        self.trajectory = Trajectory(rng, speed, self.t_min, self.t_max, sensor_height, turns)
        builder = _MeshBuilder()
        path, tangent = self._path(1.0)
        self._ground(builder, rng)
        self._objects(builder, rng, path, tangent)
        self.vertices = np.concatenate(builder.vertices).astype(np.float32)
        self.faces = np.concatenate(builder.faces).astype(np.int32)
        self.materials = np.concatenate(builder.materials).astype(np.int8)
        self.albedo = np.array([ALBEDO[m] for m in MATERIALS], dtype=np.float32)[self.materials]
        self._meshes: dict[str, Mesh] = {}

    def frame_time(self, i: int | np.ndarray) -> np.ndarray:
        """End-of-sweep time (s) of frame ``i``; sweep ``i`` spans ``[i, i + 1] / rate_hz``."""
        return (np.asarray(i, dtype=np.float64) + 1.0) / self.rate_hz

    def sweep_poses(self, i: int, n_azimuth: int) -> np.ndarray:
        """``[n_azimuth, 4, 4]`` world poses of the columns of sweep ``i`` (motion distortion)."""
        s = (np.arange(n_azimuth) + 1.0) / n_azimuth
        return self.trajectory.poses(self.frame_time(i) - (1.0 - s) / self.rate_hz)

    def mesh(self, device: str) -> Mesh:
        """The scene's Warp mesh (BVH) on ``device`` (``"cpu"``, ``"cuda"`` or ``"cuda:N"``), built once."""
        device = _warp.device_name(device)
        if device not in self._meshes:
            self._meshes[device] = build_mesh(self.vertices, self.faces, device)
        return self._meshes[device]

    def _path(self, spacing: float) -> tuple[np.ndarray, np.ndarray]:
        """Trajectory samples every ``spacing`` metres of arc length: positions and unit tangents."""
        xy = self.trajectory.position_xy(self.trajectory.grid)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        s = np.arange(0.0, arc[-1], spacing)
        t = np.interp(s, arc, self.trajectory.grid)
        return self.trajectory.position_xy(t), _unit(self.trajectory.heading(t))

    def _ground(self, b: _MeshBuilder, rng: np.random.Generator) -> None:
        """Road, kerbs, sidewalks and undulating terrain as a ribbon along the path, over a lower plane."""
        path, tangent = self._path(2.0)
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
        rh = self.road_half_width
        side = np.array([rh, rh + 0.02, rh + 3.0, rh + 6.0, rh + 10.0, rh + 15.0, rh + 21.0, rh + 28.0, rh + 38.0])
        lateral = np.concatenate([-side[::-1], [0.0], side])
        height = np.where(np.abs(lateral) < rh + 0.01, 0.0, 0.15)
        xy = path[:, None, :] + lateral[None, :, None] * normal[:, None, :]
        k, ph = rng.uniform(0.03, 0.12, size=(3, 2)), rng.uniform(0, 2 * np.pi, size=3)
        waves = sum(np.sin(xy[..., 0] * k[i, 0] + xy[..., 1] * k[i, 1] + ph[i]) for i in range(3)) / 3.0
        terrain = np.abs(lateral) > rh + 3.5
        z = height[None, :] + np.where(terrain[None, :], 0.5 * (1.0 + waves), 0.0)
        vertices = np.concatenate([xy, z[..., None]], axis=-1).reshape(-1, 3)
        n_lat = lateral.shape[0]
        r, c = np.meshgrid(np.arange(path.shape[0] - 1), np.arange(n_lat - 1), indexing="ij")
        v00 = (r * n_lat + c).reshape(-1)
        v01, v10, v11 = v00 + 1, v00 + n_lat, v00 + n_lat + 1
        quads = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])
        cell_lat = np.abs(np.tile(0.5 * (lateral[:-1] + lateral[1:]), 2 * (path.shape[0] - 1)))
        material = np.where(cell_lat < rh, MATERIALS.index("road"),
                            np.where(cell_lat < rh + 3.0, MATERIALS.index("sidewalk"), MATERIALS.index("terrain")))
        b.add(vertices, quads, material)
        lo, hi = path.min(0) - 200.0, path.max(0) + 200.0
        plane = np.array([[lo[0], lo[1], -0.3], [hi[0], lo[1], -0.3], [hi[0], hi[1], -0.3], [lo[0], hi[1], -0.3]])
        b.add(plane, np.array([[0, 1, 2], [0, 2, 3]]), "terrain")

    def _objects(self, b: _MeshBuilder, rng: np.random.Generator, path: np.ndarray, tangent: np.ndarray) -> None:
        """Buildings, poles, trees, parked cars and bushes on both sides of the road."""
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
        n = path.shape[0]
        rh = self.road_half_width

        def frame_at(s: float, lateral: float) -> tuple[np.ndarray, float]:
            k = min(n - 1, max(0, int(round(s))))
            return path[k] + lateral * normal[k], math.atan2(tangent[k, 1], tangent[k, 0])

        def clear_of_road(footprint: np.ndarray, s: float, clearance: float) -> bool:
            k = int(round(s))
            window = path[max(0, k - 80): k + 80]
            d = np.linalg.norm(footprint[:, None, :] - window[None, :, :], axis=-1)
            return bool(d.min() >= rh + clearance)

        for sign in (-1.0, 1.0):
            s = rng.uniform(0, 10)
            while s < n:  # buildings: a street front with gaps
                length, depth, h = rng.uniform(8, 25), rng.uniform(8, 15), rng.uniform(4, 20)
                if rng.random() > 0.15:
                    setback = rh + rng.uniform(*self.building_setback)
                    centre, yaw = frame_at(s + length / 2, sign * (setback + depth / 2))
                    box = _box(centre, (length, depth, h), yaw, z0=0.0)
                    if clear_of_road(box[:4, :2], s + length / 2, 0.75 * self.building_setback[0]):
                        b.add(box, BOX_FACES, "building")
                s += length + rng.uniform(2, 12)
            s = rng.uniform(0, 20)
            while s < n:  # poles with an arm
                centre, yaw = frame_at(s, sign * (rh + 1.5))
                h = rng.uniform(6, 9)
                b.add(*_cylinder(centre, 0.15, h), "pole")
                arm = centre - sign * 1.0 * np.array([-math.sin(yaw), math.cos(yaw)])
                b.add(_box(arm, (0.15, 2.0, 0.15), yaw, z0=h - 0.3), BOX_FACES, "pole")
                s += rng.uniform(15, 35)
            s = rng.uniform(0, 15) if rh >= MIN_PARKING_HALF_WIDTH else n
            while s < n:  # parked cars along the kerb (none in alleys too narrow to park in)
                if rng.random() < 0.55:
                    centre, yaw = frame_at(s, sign * (rh - 1.2))
                    yaw += rng.normal(0, 0.04)
                    b.add(_box(centre, (4.4, 1.8, 1.0), yaw, z0=0.3), BOX_FACES, "car")
                    b.add(_box(centre, (2.4, 1.6, 0.55), yaw, z0=1.3), BOX_FACES, "car")
                s += rng.uniform(5.5, 12)
            s = rng.uniform(0, 12)
            while s < n:  # trees
                centre, _ = frame_at(s, sign * (rh + rng.uniform(3.5, 6.0)))
                trunk = rng.uniform(2.0, 3.5)
                radius = rng.uniform(1.5, 3.0)
                b.add(*_cylinder(centre, 0.2, trunk + radius * 0.5), "tree")
                b.add(*_blob(np.array([*centre, trunk + radius * 0.8]), radius, rng), "tree")
                s += rng.uniform(8, 30)
            s = rng.uniform(0, 6)
            while s < n:  # bush-like clutter
                centre, _ = frame_at(s, sign * (rh + rng.uniform(3.5, 11.0)))
                radius = rng.uniform(0.4, 1.4)
                if clear_of_road(centre[None], s, 3.5):
                    b.add(*_blob(np.array([*centre, radius * 0.5]), radius, rng), "bush")
                s += rng.uniform(3, 12)


def _unit(angle: np.ndarray) -> np.ndarray:
    return np.stack([np.cos(angle), np.sin(angle)], axis=-1)


def _rot_z(a: np.ndarray) -> np.ndarray:
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([c, -s, z, s, c, z, z, z, o], -1).reshape(-1, 3, 3)


def _rot_y(a: np.ndarray) -> np.ndarray:
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([c, z, s, z, o, z, -s, z, c], -1).reshape(-1, 3, 3)


def _rot_x(a: np.ndarray) -> np.ndarray:
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([o, z, z, z, c, -s, z, s, c], -1).reshape(-1, 3, 3)


BOX_FACES = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                      [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])


def _box(centre_xy: np.ndarray, size: tuple[float, float, float], yaw: float, z0: float) -> np.ndarray:
    """8 corners of a yawed box standing at height ``z0``: bottom ring first, then top."""
    lx, ly, h = size[0] / 2, size[1] / 2, size[2]
    corners = np.array([[-lx, -ly], [lx, -ly], [lx, ly], [-lx, ly]])
    c, s = math.cos(yaw), math.sin(yaw)
    xy = corners @ np.array([[c, s], [-s, c]]) + centre_xy
    return np.vstack([np.column_stack([xy, np.full(4, z0)]), np.column_stack([xy, np.full(4, z0 + h)])])


def _cylinder(base_xy: np.ndarray, radius: float, height: float, sides: int = 8) -> tuple[np.ndarray, np.ndarray]:
    a = np.arange(sides) * 2 * np.pi / sides
    ring = base_xy + radius * _unit(a)
    vertices = np.vstack([np.column_stack([ring, np.zeros(sides)]), np.column_stack([ring, np.full(sides, height)])])
    i, j = np.arange(sides), (np.arange(sides) + 1) % sides
    faces = np.concatenate([np.stack([i, j, j + sides], 1), np.stack([i, j + sides, i + sides], 1),
                            np.stack([np.full(sides - 2, sides), j[1:-1] + sides, j[2:] + sides - 1], 1)])
    return vertices, faces


_ICO_T = (1 + 5**0.5) / 2
_ICO_V = np.array([[-1, _ICO_T, 0], [1, _ICO_T, 0], [-1, -_ICO_T, 0], [1, -_ICO_T, 0], [0, -1, _ICO_T],
                   [0, 1, _ICO_T], [0, -1, -_ICO_T], [0, 1, -_ICO_T], [_ICO_T, 0, -1], [_ICO_T, 0, 1],
                   [-_ICO_T, 0, -1], [-_ICO_T, 0, 1]]) / math.sqrt(1 + _ICO_T**2)
_ICO_F = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                   [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                   [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]])


def _blob(centre: np.ndarray, radius: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """An irregular, lumpy ball (foliage): a once-subdivided icosahedron with jittered radii."""
    edges = np.sort(np.concatenate([_ICO_F[:, [0, 1]], _ICO_F[:, [1, 2]], _ICO_F[:, [2, 0]]]), axis=1)
    unique, inverse = np.unique(edges, axis=0, return_inverse=True)
    mid = _ICO_V[unique].mean(axis=1)
    vertices = np.vstack([_ICO_V, mid / np.linalg.norm(mid, axis=1, keepdims=True)])
    m = inverse.reshape(3, -1).T + len(_ICO_V)  # midpoints of edges (0,1), (1,2), (2,0) per face
    f = _ICO_F
    faces = np.concatenate([np.stack([f[:, 0], m[:, 0], m[:, 2]], 1), np.stack([f[:, 1], m[:, 1], m[:, 0]], 1),
                            np.stack([f[:, 2], m[:, 2], m[:, 1]], 1), m])
    scale = radius * rng.uniform(0.7, 1.2, size=(len(vertices), 1)) * np.array([1.0, 1.0, rng.uniform(0.6, 1.0)])
    return centre + vertices * scale, faces


def simulate_scan(
    scene: SyntheticScene,
    pose: np.ndarray,
    column_poses: np.ndarray | None = None,
    n_azimuth: int = 2000,
    range_noise: float = 0.0,
    seed: int = 0,
    min_range: float = 2.5,
    device: str | None = None,
    sensor: str = "hdl64",
) -> Frame:
    """Cast one sweep of a spinning multi-beam sensor.

    Args:
        scene: the scene to scan.
        pose: 4×4 ``T_world_lidar`` at the end of the sweep (the frame's ground truth).
        column_poses: optional ``[n_azimuth, 4, 4]`` per-column poses (motion distortion, e.g.
            :meth:`SyntheticScene.sweep_poses`); by default every column is cast from ``pose``.
        n_azimuth: azimuth steps per revolution; range_noise: Gaussian range noise σ (m).
        seed: seeds the noise; min_range: returns closer than this (the ego vehicle) are dropped.
        device: device of the ray cast (``"cpu"``, ``"cuda"`` or ``"cuda:N"``); by default the CPU, or CUDA where
            Warp has no CPU back-end (a CUDA-only build). The output is on the host either way.
        sensor: a :data:`SENSORS` name, the ring elevations.

    Returns:
        A :class:`Frame`: points ``[N, 3]`` float32 in each column's sensor frame, column-major (in firing
        order), per-point ``timestamps`` in ``(0, 1]``, ``intensity``, ``material`` (the :data:`MATERIALS` index of
        the face each ray hit; :data:`GROUND` lists the ground's) and ``pose``.
    """
    n_azimuth = check_positive("n_azimuth", n_azimuth, integer=True)
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        raise ValueError(f"pose must be a finite 4x4 matrix, got shape {pose.shape}")
    if column_poses is None:
        column_poses = np.broadcast_to(pose, (n_azimuth, 4, 4))
    column_poses = np.asarray(column_poses, dtype=np.float64)
    if column_poses.shape != (n_azimuth, 4, 4) or not np.isfinite(column_poses).all():
        raise ValueError(f"column_poses must be finite with shape ({n_azimuth}, 4, 4), got {column_poses.shape}")
    if range_noise < 0 or not math.isfinite(range_noise):
        raise ValueError(f"range_noise must be finite and >= 0, got {range_noise}")
    if sensor not in SENSORS:
        raise ValueError(f"unknown sensor {sensor!r}; known: {sorted(SENSORS)}")
    device = _warp.default_host_device() if device is None else _warp.device_name(device)
    mesh = scene.mesh(device)
    s = (np.arange(n_azimuth) + 1.0) / n_azimuth
    azimuth = np.pi - 2 * np.pi * s
    elevation = np.deg2rad(SENSORS[sensor])
    returns = cast_sweep(mesh, scene.albedo, column_poses, azimuth, elevation, min_range=min_range,
                         max_range=scene.max_range, range_noise=range_noise, seed=seed)
    keep = returns.hit
    stamps = np.repeat(s, elevation.shape[0])[keep]
    return Frame(returns.points[keep], stamps, pose.copy(), 0, None, None, returns.intensity[keep],
                 scene.materials[returns.face[keep]].astype(np.int64))


def generate_sequence(
    out_dir: Path | str,
    n_frames: int = 30,
    seed: int = 0,
    motion_distortion: bool = False,
    range_noise: float = 0.0,
    n_azimuth: int = 2000,
    speed: float = 10.0,
    rate_hz: float = 10.0,
    device: str | None = None,
) -> Path:
    """Write a synthetic KITTI-format sequence and return ``out_dir`` (``device``: of the ray cast, as in
    :func:`simulate_scan`).

    Layout: ``velodyne/NNNNNN.bin`` (float32 x, y, z, intensity), ``timestamps/NNNNNN.npy`` (float32
    per-point times in ``(0, 1]``), ``calib.txt`` (``Tr`` = identity, so camera and LiDAR frames agree),
    ``times.txt`` (seconds, frame 0 at 0) and ``poses.txt`` (ground truth ``T_lidar0_lidar`` at the end
    of each sweep, frame 0 = identity). Read it back with :class:`kdd_warp.datasets.kitti.KittiSequence`.
    """
    check_positive("n_frames", n_frames, integer=True)
    out = Path(out_dir)
    (out / "velodyne").mkdir(parents=True, exist_ok=True)
    (out / "timestamps").mkdir(exist_ok=True)
    scene = SyntheticScene(seed, n_frames, speed, rate_hz)
    world = scene.trajectory.poses(scene.frame_time(np.arange(n_frames)))
    for i in range(n_frames):
        columns = scene.sweep_poses(i, n_azimuth) if motion_distortion else None
        frame = simulate_scan(scene, world[i], columns, n_azimuth, range_noise, seed * 100003 + i, device=device)
        write_bin(out / "velodyne" / f"{i:06d}.bin", frame.points, frame.intensity)
        np.save(out / "timestamps" / f"{i:06d}.npy", frame.timestamps.astype(np.float32))
    write_kitti_poses(out / "poses.txt", np.linalg.inv(world[0]) @ world)
    write_calib(out / "calib.txt", np.eye(4))
    np.savetxt(out / "times.txt", np.arange(n_frames) / rate_hz, fmt="%.6f")
    return out


CACHE_ENV = "KDD_WARP_CACHE"  # overrides the cache root (default: $XDG_CACHE_HOME/kdd_warp or ~/.cache/kdd_warp)
_GENERATOR_SOURCES = (Path(__file__), Path(raycast.__file__), Path(raycast_kernels.__file__))  # hashed into the key


def cache_root() -> Path:
    """Where kdd_warp keeps generated data: ``$KDD_WARP_CACHE``, else ``$XDG_CACHE_HOME/kdd_warp``, else
    ``~/.cache/kdd_warp``."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "kdd_warp"


def cached_sequence(n_frames: int = 30, seed: int = 0, motion_distortion: bool = False, range_noise: float = 0.0,
                    n_azimuth: int = 2000, speed: float = 10.0, rate_hz: float = 10.0, device: str | None = None,
                    root: Path | str | None = None) -> tuple[Path, bool]:
    """``(folder, generated)``: the :func:`generate_sequence` of these parameters, written once under
    ``root / "synthetic"`` (default :func:`cache_root`) in a folder named by a hash of the parameters, the ray-cast
    device type and the generator's source; ``generated`` says whether this call wrote it. The folder appears
    complete or not at all (written beside it, then renamed), so concurrent runs share one copy."""
    check_positive("n_frames", n_frames, integer=True)
    kind = _warp.device_name(device or _warp.default_host_device()).split(":")[0]
    params = {"n_frames": int(n_frames), "seed": int(seed), "motion_distortion": bool(motion_distortion),
              "range_noise": float(range_noise), "n_azimuth": int(n_azimuth), "speed": float(speed),
              "rate_hz": float(rate_hz), "device": kind}
    digest = hashlib.sha256(json.dumps(params, sort_keys=True).encode())
    for source in _GENERATOR_SOURCES:
        digest.update(source.read_bytes())
    base = Path(root) if root is not None else cache_root()
    folder = base / "synthetic" / f"{n_frames}f_seed{seed}_{digest.hexdigest()[:12]}"
    if folder.is_dir():
        return folder, False
    folder.parent.mkdir(parents=True, exist_ok=True)
    partial = Path(tempfile.mkdtemp(prefix=f".{folder.name}-", dir=folder.parent))
    try:
        generate_sequence(partial, n_frames, seed, motion_distortion, range_noise, n_azimuth, speed, rate_hz, device)
        (partial / "parameters.json").write_text(json.dumps(params, indent=2))
        os.replace(partial, folder)
    except OSError:
        if not folder.is_dir():
            raise
    finally:
        shutil.rmtree(partial, ignore_errors=True)
    return folder, True
