"""Ray casting of a spinning multi-beam LiDAR sweep against a triangle mesh (the synthetic sensor)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import warp as wp

from .. import _warp
from ..kernels import raycast as K


class SweepReturns(NamedTuple):
    """Per ray (column-major: ``column · n_rings + ring``): ``points [R, 3]`` float32 in its column's sensor frame,
    ``intensity [R]`` float32, ``hit [R]`` bool (points and intensity are 0 where it is False), ``face [R]`` int32 the
    mesh face hit (-1 where none)."""

    points: np.ndarray
    intensity: np.ndarray
    hit: np.ndarray
    face: np.ndarray


def build_mesh(vertices: np.ndarray, faces: np.ndarray, device: str) -> wp.Mesh:
    """A Warp mesh (BVH) of ``vertices [V, 3]`` and triangle ``faces [F, 3]`` (int) on ``device``."""
    _warp.init()
    return wp.Mesh(points=wp.array(np.asarray(vertices, dtype=np.float32), dtype=wp.vec3, device=device),
                   indices=wp.array(np.asarray(faces, dtype=np.int32).reshape(-1), dtype=wp.int32, device=device))


def cast_sweep(
    mesh: wp.Mesh,
    face_albedo: np.ndarray,
    column_poses: np.ndarray,
    azimuths: np.ndarray,
    elevations: np.ndarray,
    *,
    min_range: float,
    max_range: float,
    range_noise: float = 0.0,
    seed: int = 0,
) -> SweepReturns:
    """Cast one ray per (column, ring) on the mesh's device: column ``c`` from ``column_poses[c]`` (``[C, 4, 4]``
    mesh-frame sensor poses) at azimuth ``azimuths[c]``, ring ``e`` at elevation ``elevations[e]`` (rad). A return
    is kept within ``[min_range, max_range]`` after adding Gaussian range noise σ = ``range_noise`` (seeded);
    its intensity is the face's albedo × ``(0.3 + 0.7 |cos incidence|)``. Unchecked (the caller validates);
    the results are on the host."""
    device = mesh.device
    n_rays = len(azimuths) * len(elevations)

    def array(values: np.ndarray, dtype) -> wp.array:
        return wp.array(np.ascontiguousarray(values, dtype=np.float32), dtype=dtype, device=device)

    scene, columns, sensor, out = K.Scene(), K.Columns(), K.Sensor(), K.Returns()
    scene.mesh, scene.face_albedo = mesh.id, array(face_albedo, float)
    columns.rotations = array(column_poses[:, :3, :3], wp.mat33)
    columns.origins = array(column_poses[:, :3, 3], wp.vec3)
    columns.azimuths = array(azimuths, float)
    sensor.elevations, sensor.seed = array(elevations, float), int(seed)
    sensor.min_range, sensor.max_range, sensor.range_noise = float(min_range), float(max_range), float(range_noise)
    out.points = wp.empty(n_rays, dtype=wp.vec3, device=device)
    out.intensity = wp.empty(n_rays, dtype=float, device=device)
    out.hit = wp.empty(n_rays, dtype=wp.int32, device=device)
    out.face = wp.empty(n_rays, dtype=wp.int32, device=device)
    wp.launch(K.cast_sweep, n_rays, device=device, inputs=[scene, columns, sensor, out])
    return SweepReturns(out.points.numpy(), out.intensity.numpy(), out.hit.numpy().astype(bool), out.face.numpy())
