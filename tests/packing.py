"""Point clouds stored compactly in test fixtures: 16 bits per coordinate over the cloud's box."""

from __future__ import annotations

import numpy as np


def quantise(points: np.ndarray, key: str) -> dict[str, np.ndarray]:
    """``points`` ``[N, 3]`` as ``{key}/lo``, ``{key}/step`` (float64 per axis) and ``{key}/q`` (uint16)."""
    lo, hi = points.min(0), points.max(0)
    step = np.maximum(hi - lo, 1e-9) / 65535
    return {f"{key}/lo": lo, f"{key}/step": step, f"{key}/q": np.round((points - lo) / step).astype(np.uint16)}


def unquantise(arrays, key: str) -> np.ndarray:
    """The float64 points of :func:`quantise`'s ``key`` in ``arrays`` (a dict or an open npz)."""
    return arrays[f"{key}/lo"] + arrays[f"{key}/q"].astype(np.float64) * arrays[f"{key}/step"]
