"""kdd_warp: the compute core of KDD-LOAM as NVIDIA Warp kernels behind torch ops.

Public names are imported on first use, so ``import kdd_warp`` stays light (no open3d, no model code).
"""

from __future__ import annotations

from ._lazy import lazy_exports

__version__ = "0.1.0"

_EXPORTS = {
    "radius_neighbors": "ops.neighbors",
    "knn": "ops.neighbors",
    "grid_subsample": "ops.subsample",
    "kpconv": "ops.kpconv",
    "kernel_points": "models.kernel_points",
    "estimate_normals": "ops.normals",
    "fpfh": "ops.fpfh",
    "match_descriptors": "ops.matching",
    "ransac_register": "ops.ransac",
    "icp_normal_equations": "ops.icp",
    "icp": "ops.icp",
    "RegistrationResult": "result",
    "register": "registration",
    "select_keypoints": "models.keypoints",
    "TCKDD": "models.tckdd",
    "VoxelHashMap": "structures.voxel_map",
    "OdometryConfig": "odometry.config",
    "KDDOdometry": "odometry.pipeline",
    "BatchOdometry": "odometry.batch",
}

__all__ = ["__version__", *_EXPORTS]

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, ("__version__",))
