"""Constant-velocity motion compensation: move each point to the end-of-sweep sensor frame."""

import warp as wp

from .linalg import se3_exp


@wp.kernel
def deskew(
    points: wp.array(dtype=wp.vec3d),
    stamps: wp.array(dtype=wp.float64),
    rho: wp.vec3d,
    phi: wp.vec3d,
    out: wp.array(dtype=wp.vec3d),
):
    """``out_i = exp((s_i − 1)·ξ) · p_i`` with ``ξ = (ρ, φ)`` the sweep's motion and ``s_i ∈ [0, 1]``."""
    i = wp.tid()
    s = stamps[i] - wp.float64(1.0)
    R, t = se3_exp(s * rho, s * phi)
    out[i] = R * points[i] + t
