"""Local frames: the kernels compute in coordinates relative to a float64 origin near the data.

float32 keeps 24 bits: at 5e6 m (UTM northings) its spacing is 0.5 m. Every op that casts to float32 or solves a
system whose conditioning depends on the distance to the origin first subtracts, in float64, an origin taken from
the data (the bounding-box centre, or a voxel corner where voxel boundaries must stay put) and adds it back to
what it returns. ``COORDINATE_LIMIT`` bounds the coordinates the ops accept (float64 keeps 0.1 µm there).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import warp as wp

from . import _warp
from ._limits import INDEX_LIMIT
from .kernels import local_frame as K

COORDINATE_LIMIT = 1e9  # metres: beyond any georeferenced frame (the Earth's radius is 6.4e6 m)


def bounds(points: torch.Tensor, name: str) -> tuple[list[float], list[float]]:
    """Per-axis ``(lower, upper)`` of a non-empty ``[N, 3]`` cloud (one host read), checked finite (NaN and inf
    propagate to the bounds, so this is also the finiteness check) and against ``COORDINATE_LIMIT``."""
    return many_bounds([points], name)[0]


def many_bounds(clouds: list[torch.Tensor], name: str | list[str]) -> list[tuple[list[float], list[float]]]:
    """:func:`bounds` of each non-empty cloud of ``clouds``, in one host read for all; ``name`` is every cloud's
    name in the errors, or a list of one per cloud."""
    rows = torch.stack([torch.cat(torch.aminmax(points, dim=0)).double() for points in clouds]).tolist() \
        if clouds else []
    names = [name] * len(rows) if isinstance(name, str) else name
    for values, name in zip(rows, names, strict=True):
        if not all(map(math.isfinite, values)):
            raise ValueError(f"{name} contains NaN or inf")
        if max(map(abs, values)) > COORDINATE_LIMIT:
            raise ValueError(f"{name} has coordinates beyond ±{COORDINATE_LIMIT:g} m")
    return [(values[:3], values[3:]) for values in rows]


def centre(lo: list[float], hi: list[float]) -> list[float]:
    """The bounding-box centre."""
    return [0.5 * (a + b) for a, b in zip(lo, hi, strict=True)]


def local(points: torch.Tensor, origin, dtype: torch.dtype = torch.float32,
          out: torch.Tensor | None = None) -> torch.Tensor:
    """``points [N, 3]`` (float32/float64) ``− origin`` (3 host values) computed in float64, in ``dtype`` (float32 or
    float64), contiguous: a new tensor, or ``out`` (contiguous, ``[N, 3]`` of that dtype) written and returned."""
    if out is None:
        out = torch.empty(points.shape, dtype=dtype, device=points.device)
    if points.shape[0]:
        source, target = _warp.vec3_type(points.dtype), _warp.vec3_type(out.dtype)
        o = wp.vec3d(*(float(v) for v in np.ravel(origin)))
        with _warp.scoped(points) as device:
            wp.launch(K.OVERLOADS[source, target], points.shape[0], device=device,
                      inputs=[_warp.to_arg(points, source), o, _warp.to_arg(out, target)])
    return out


def translation(origin) -> np.ndarray:
    """The 4×4 translation by ``origin``."""
    T = np.eye(4)
    T[:3, 3] = np.asarray(origin, dtype=np.float64)
    return T


def to_local(T: np.ndarray, origin) -> np.ndarray:
    """A transform between world frames as one between the frames moved to ``origin``: ``S⁻¹ T S``."""
    S = translation(origin)
    return np.linalg.inv(S) @ T @ S


def to_world(T: np.ndarray, origin) -> np.ndarray:
    """The inverse of :func:`to_local`: ``S T S⁻¹``."""
    S = translation(origin)
    return S @ T @ np.linalg.inv(S)


def check_scalar_limit(name: str, value: float, limit: float) -> float:
    """A scalar that a kernel takes as float32 or int32 must stay below ``limit``."""
    if value > limit:
        raise ValueError(f"{name} must be <= {limit:g}, got {value:g}")
    return value


def check_iterations(name: str, value: int) -> int:
    """An iteration count passed to a kernel as int32."""
    if value > INDEX_LIMIT:
        raise ValueError(f"{name} must be < 2^31 (a kernel's int32), got {value}")
    return value
