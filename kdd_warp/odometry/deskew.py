"""Constant-velocity deskew (motion compensation) of a LiDAR sweep.

The sensor is assumed to move with constant twist over the sweep: with ``Δ = T_prev_end⁻¹ · T_end`` the
previous sweep's relative motion and ``ξ = log Δ``, a point stamped at sweep fraction ``s`` is moved into the
end-of-sweep frame by ``exp((s − 1)·ξ)``. Timestamps are sweep fractions in ``[0, 1]``, or seconds (any other
range, or a span under half of ``[0, 1]`` such as the 0.1 s of a 10 Hz sweep), which are rescaled to
``[0, 1]`` by their own min and max.
"""

from __future__ import annotations

import numpy as np
import torch
import warp as wp

from .. import _warp
from ..kernels import deskew as K
from ..ops.icp import se3_log


def normalise_timestamps(stamps: torch.Tensor) -> torch.Tensor:
    """Sweep fractions in ``[0, 1]`` (float64, same device) from fractions or seconds; no host sync."""
    t = stamps.double()
    lo, hi = t.min(), t.max()
    span = hi - lo
    is_fraction = (lo >= 0) & (hi <= 1) & (span >= 0.5)
    rescaled = torch.where(span > 0, (t - lo) / torch.where(span > 0, span, 1.0), torch.ones_like(t))
    return torch.where(is_fraction, t, rescaled)


def deskew(points: torch.Tensor, stamps: torch.Tensor, motion: np.ndarray) -> torch.Tensor:
    """Points ``[N, 3]`` stamped with sweep fractions ``[N]`` (see :func:`normalise_timestamps`) moved into the
    end-of-sweep frame under the constant sweep motion ``motion`` (4×4). Same dtype and device as ``points``;
    inputs are trusted (the pipeline checks them)."""
    if points.shape[0] == 0:
        return points
    xi = se3_log(motion)
    p64 = points.double().contiguous()
    out = torch.empty_like(p64)
    with _warp.scoped(p64) as device:
        wp.launch(K.deskew, p64.shape[0], device=device,
                  inputs=[_warp.to_warp(p64, wp.vec3d), _warp.to_warp(stamps.double().contiguous()),
                          wp.vec3d(*xi[:3].tolist()), wp.vec3d(*xi[3:].tolist()), _warp.to_warp(out, wp.vec3d)])
    return out.to(points.dtype)
