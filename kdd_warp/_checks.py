"""Input validation at the public boundary: one check per argument, errors that name the argument."""

from __future__ import annotations

import math

import torch

FLOAT_DTYPES = (torch.float32, torch.float64)
INDEX_LIMIT = 2**31 - 1  # Warp indexes arrays with int32


def check_tensor(name: str, t, dtypes=FLOAT_DTYPES, ndim: int | None = None) -> torch.Tensor:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dtype not in dtypes:
        names = ", ".join(str(d).removeprefix("torch.") for d in dtypes)
        raise TypeError(f"{name} must have dtype {names}, got {str(t.dtype).removeprefix('torch.')}")
    if ndim is not None and t.dim() != ndim:
        raise ValueError(f"{name} must be {ndim}-D, got shape {tuple(t.shape)}")
    if t.device.type not in ("cpu", "cuda"):
        raise ValueError(f"{name} is on {t.device}: kdd_warp runs on cpu or cuda")
    if t.numel() and t.dtype.is_floating_point and not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} contains NaN or inf")
    if t.shape and t.shape[0] > INDEX_LIMIT:
        raise ValueError(f"{name} has {t.shape[0]} rows, more than the int32 index limit {INDEX_LIMIT}")
    return t


def check_points(name: str, t) -> torch.Tensor:
    """A finite float32/float64 ``[N, 3]`` tensor."""
    check_tensor(name, t, FLOAT_DTYPES, ndim=2)
    if t.shape[1] != 3:
        raise ValueError(f"{name} must have shape [N, 3], got {tuple(t.shape)}")
    return t


def check_same_device(**tensors: torch.Tensor | None) -> torch.device:
    """All given tensors on one device; returns it."""
    items = [(k, v) for k, v in tensors.items() if v is not None]
    device = items[0][1].device
    for k, v in items[1:]:
        if v.device != device:
            raise ValueError(f"{k} is on {v.device} but {items[0][0]} is on {device}: move them to one device")
    return device


def check_same_dtype(**tensors: torch.Tensor) -> torch.dtype:
    items = list(tensors.items())
    dtype = items[0][1].dtype
    for k, v in items[1:]:
        if v.dtype != dtype:
            raise TypeError(f"{k} has dtype {v.dtype} but {items[0][0]} has {dtype}")
    return dtype


def check_positive(name: str, value, integer: bool = False) -> float | int:
    """A finite, strictly positive number (an int when ``integer``)."""
    if integer:
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f"{name} must be an int, got {type(value).__name__}")
        if value <= 0:
            raise ValueError(f"{name} must be > 0, got {value}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name} must be finite and > 0, got {value}")
    return value


def check_lengths(name: str, lengths, total: int, device: torch.device) -> list[int]:
    """Per-cloud row counts of a stacked batch; ``None`` means one cloud. Returns them as host ints."""
    if lengths is None:
        return [total]
    if isinstance(lengths, torch.Tensor):
        if lengths.dtype not in (torch.int32, torch.int64):
            raise TypeError(f"{name} must be an integer tensor, got {lengths.dtype}")
        if lengths.dim() != 1:
            raise ValueError(f"{name} must be 1-D, got shape {tuple(lengths.shape)}")
        if lengths.device != device:
            raise ValueError(f"{name} is on {lengths.device} but the points are on {device}")
        values = [int(v) for v in lengths.tolist()]
    else:
        values = [int(v) for v in lengths]
    if not values:
        raise ValueError(f"{name} must hold at least one cloud")
    if any(v < 0 for v in values):
        raise ValueError(f"{name} must be non-negative, got {values}")
    if sum(values) != total:
        raise ValueError(f"{name} sums to {sum(values)} but there are {total} rows")
    return values


def offsets(lengths: list[int]) -> list[int]:
    """Start row of each cloud, plus the end: ``[0, l0, l0+l1, ...]``."""
    out = [0]
    for v in lengths:
        out.append(out[-1] + v)
    return out
