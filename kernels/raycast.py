"""Ray casting of a spinning multi-beam LiDAR against a triangle mesh (``wp.Mesh`` BVH).

One thread per ray; rays are ordered column-major (``tid = column · n_rings + ring``). Each azimuth
column has its own sensor pose (rotation + origin in the mesh frame), so a sweep cast from the poses
along the trajectory carries the motion distortion of a real sensor. Hits are returned in the sensor
frame of their own column, as a real LiDAR reports them.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def cast_sweep(
    mesh: wp.uint64,
    rotations: wp.array(dtype=wp.mat33),
    origins: wp.array(dtype=wp.vec3),
    azimuths: wp.array(dtype=float),
    elevations: wp.array(dtype=float),
    face_albedo: wp.array(dtype=float),
    min_range: float,
    max_range: float,
    range_noise: float,
    seed: int,
    out_points: wp.array(dtype=wp.vec3),
    out_intensity: wp.array(dtype=float),
    out_hit: wp.array(dtype=wp.int32),
):
    tid = wp.tid()
    n_rings = elevations.shape[0]
    column = tid // n_rings
    ring = tid - column * n_rings
    az = azimuths[column]
    el = elevations[ring]
    local = wp.vec3(wp.cos(el) * wp.cos(az), wp.cos(el) * wp.sin(az), wp.sin(el))
    direction = rotations[column] * local
    out_hit[tid] = 0
    out_points[tid] = wp.vec3(0.0, 0.0, 0.0)
    out_intensity[tid] = 0.0
    hit = wp.mesh_query_ray(mesh, origins[column], direction, max_range)
    if not hit.result:
        return
    r = hit.t
    if range_noise > 0.0:
        state = wp.rand_init(seed, tid)
        r = r + range_noise * wp.randn(state)
    if r < min_range or r > max_range:
        return
    out_hit[tid] = 1
    out_points[tid] = local * r
    incidence = wp.abs(wp.dot(hit.normal, direction))
    out_intensity[tid] = face_albedo[hit.face] * (0.3 + 0.7 * incidence)
