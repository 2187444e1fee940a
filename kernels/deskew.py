"""Constant-velocity motion compensation: move each point to the end-of-sweep sensor frame."""

import warp as wp

from .linalg import se3_exp


@wp.func
def deskew_point(p: wp.vec3d, s: wp.float64, rho: wp.vec3d, phi: wp.vec3d) -> wp.vec3d:
    """``exp((s − 1)·ξ) · p`` with ``ξ = (ρ, φ)`` the sweep's motion and ``s ∈ [0, 1]`` the point's sweep fraction."""
    a = s - wp.float64(1.0)
    R, t = se3_exp(a * rho, a * phi)
    return R * p + t
