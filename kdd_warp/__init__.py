"""kdd_warp: the compute core of KDD-LOAM as NVIDIA Warp kernels behind torch ops."""

__version__ = "0.1.0"

from .ops.neighbors import knn, radius_neighbors
from .ops.subsample import grid_subsample

__all__ = ["__version__", "grid_subsample", "knn", "radius_neighbors"]
