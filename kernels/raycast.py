"""Ray casting of a spinning multi-beam LiDAR against a triangle mesh (``wp.Mesh`` BVH).

One thread per ray; rays are ordered column-major (``tid = column · n_rings + ring``). Each azimuth
column has its own sensor pose (rotation + origin in the mesh frame), so a sweep cast from the poses
along the trajectory carries the motion distortion of a real sensor. Hits are returned in the sensor
frame of their own column, as a real LiDAR reports them.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.struct
class Scene:
    """The mesh (its ``wp.Mesh`` id) and each face's reflectance."""

    mesh: wp.uint64
    face_albedo: wp.array(dtype=float)


@wp.struct
class Columns:
    """Per azimuth column: the sensor's rotation and origin in the mesh frame, and the azimuth (rad)."""

    rotations: wp.array(dtype=wp.mat33)
    origins: wp.array(dtype=wp.vec3)
    azimuths: wp.array(dtype=float)


@wp.struct
class Sensor:
    """The rings' elevations (rad), the kept range ``[min_range, max_range]`` and the Gaussian range noise σ
    (seeded by ``seed``)."""

    elevations: wp.array(dtype=float)
    min_range: float
    max_range: float
    range_noise: float
    seed: int


@wp.struct
class Returns:
    """Per ray: the return in its column's sensor frame, its intensity, whether it hit (0 / 1; zeros if not) and the
    mesh face it hit (-1 if none)."""

    points: wp.array(dtype=wp.vec3)
    intensity: wp.array(dtype=float)
    hit: wp.array(dtype=wp.int32)
    face: wp.array(dtype=wp.int32)


@wp.kernel
def cast_sweep(scene: Scene, columns: Columns, sensor: Sensor, out: Returns):
    tid = wp.tid()
    n_rings = sensor.elevations.shape[0]
    column = tid // n_rings
    ring = tid - column * n_rings
    az = columns.azimuths[column]
    el = sensor.elevations[ring]
    local = wp.vec3(wp.cos(el) * wp.cos(az), wp.cos(el) * wp.sin(az), wp.sin(el))
    direction = columns.rotations[column] * local
    out.hit[tid] = 0
    out.face[tid] = -1
    out.points[tid] = wp.vec3(0.0, 0.0, 0.0)
    out.intensity[tid] = 0.0
    hit = wp.mesh_query_ray(scene.mesh, columns.origins[column], direction, sensor.max_range)
    if not hit.result:
        return
    r = hit.t
    if sensor.range_noise > 0.0:
        state = wp.rand_init(sensor.seed, tid)
        r = r + sensor.range_noise * wp.randn(state)
    if r < sensor.min_range or r > sensor.max_range:
        return
    out.hit[tid] = 1
    out.face[tid] = hit.face
    out.points[tid] = local * r
    incidence = wp.abs(wp.dot(hit.normal, direction))
    out.intensity[tid] = scene.face_albedo[hit.face] * (0.3 + 0.7 * incidence)
