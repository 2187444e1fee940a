"""Point normals by PCA of each point's neighbourhood (float64 covariance, ``wp.eig3``).

The normal is the eigenvector of the smallest eigenvalue of the neighbourhood covariance, flipped to face
the viewpoint; the curvature (surface variation) is ``λ_min / (λ0 + λ1 + λ2)``.
"""

import warp as wp

from .linalg import smallest_eigenvector

wp.set_module_options({"enable_backward": False})


@wp.kernel
def pca_normals(
    points: wp.array(dtype=wp.vec3d),
    neighbors: wp.array2d(dtype=wp.int64),
    viewpoint: wp.vec3d,
    normals: wp.array(dtype=wp.vec3d),
    curvature: wp.array(dtype=wp.float64),
):
    """One thread per point; ``neighbors`` rows are padded with ``len(points)``. Fewer than 3 neighbours:
    zero normal and curvature."""
    i = wp.tid()
    n_points = wp.int64(points.shape[0])
    normals[i] = wp.vec3d()
    curvature[i] = wp.float64(0.0)
    count = int(0)
    mean = wp.vec3d()
    for h in range(neighbors.shape[1]):
        j = neighbors[i, h]
        if j < n_points:
            mean += points[j]
            count += 1
    if count < 3:
        return
    mean = mean / wp.float64(count)
    cov = wp.mat33d()
    for h in range(neighbors.shape[1]):
        j = neighbors[i, h]
        if j < n_points:
            d = points[j] - mean
            cov += wp.outer(d, d)
    n, lam, k = smallest_eigenvector(cov)
    if wp.dot(n, viewpoint - points[i]) < wp.float64(0.0):
        n = -n
    normals[i] = n
    total = lam[0] + lam[1] + lam[2]
    if total > wp.float64(0.0):
        curvature[i] = wp.max(lam[k], wp.float64(0.0)) / total
