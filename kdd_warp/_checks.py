"""Input validation at the public boundary: one check per argument, errors that name the argument."""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import numpy as np
import torch

from ._limits import INDEX_LIMIT, MEMORY_LIMIT

FLOAT_DTYPES = (torch.float32, torch.float64)
TRANSFORM_TOLERANCE = 1e-6  # |RRᵀ − I|, |bottom row − (0, 0, 0, 1)| entrywise
_EYE3, _BOTTOM_ROW = np.eye(3), np.array([0.0, 0.0, 0.0, 1.0])


def is_int(value) -> bool:
    """A Python or numpy integer, not a bool."""
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


def is_number(value) -> bool:
    """A Python or numpy real number, not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def check_tensor(name: str, t, dtypes=FLOAT_DTYPES, ndim: int | None = None, finite: bool = True) -> torch.Tensor:
    """A tensor of one of ``dtypes`` (and ``ndim``), on cpu or cuda; with ``finite``, free of NaN and inf (a host
    read: an op that reads the bounds anyway passes ``False`` and checks them instead)."""
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dtype not in dtypes:
        names = ", ".join(str(d).removeprefix("torch.") for d in dtypes)
        raise TypeError(f"{name} must have dtype {names}, got {str(t.dtype).removeprefix('torch.')}")
    if ndim is not None and t.dim() != ndim:
        raise ValueError(f"{name} must be {ndim}-D, got shape {tuple(t.shape)}")
    if t.device.type not in ("cpu", "cuda"):
        raise ValueError(f"{name} is on {t.device}: kdd_warp runs on cpu or cuda")
    if finite and t.numel() and t.dtype.is_floating_point and not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} contains NaN or inf")
    if t.shape and t.shape[0] > INDEX_LIMIT:
        raise ValueError(f"{name} has {t.shape[0]} rows, more than the int32 index limit {INDEX_LIMIT}")
    return t


def check_values(finite: dict[str, torch.Tensor], conditions: tuple[tuple[torch.Tensor, str], ...] = ()) -> None:
    """Value checks of an op's inputs (on one device) in one host read: each tensor of ``finite`` free of NaN and inf
    (``ValueError`` naming the first that is not), then each ``(flag, message)`` of ``conditions`` (a 0-d bool
    tensor) true (``ValueError(message)`` for the first that is not)."""
    flags = [torch.isfinite(t).all() for t in finite.values()] + [flag for flag, _ in conditions]
    if not flags:
        return
    ok = torch.stack(flags).tolist()
    for name, good in zip(finite, ok, strict=False):
        if not good:
            raise ValueError(f"{name} contains NaN or inf")
    for (_, message), good in zip(conditions, ok[len(finite):], strict=True):
        if not good:
            raise ValueError(message)


def check_points(name: str, t, finite: bool = True) -> torch.Tensor:
    """A float32/float64 ``[N, 3]`` tensor, finite unless ``finite`` is off (see :func:`check_tensor`)."""
    check_tensor(name, t, FLOAT_DTYPES, ndim=2, finite=finite)
    if t.shape[1] != 3:
        raise ValueError(f"{name} must have shape [N, 3], got {tuple(t.shape)}")
    return t


def as_tensor(name: str, value, device: torch.device | None) -> torch.Tensor:
    """A torch tensor of a float numpy array (copied to ``device``, default the CPU) or of a tensor (which must be
    on ``device`` when given: ``cuda`` matches any CUDA device, ``cuda:1`` only that one). Dtype and shape are the
    caller's checks."""
    if isinstance(value, np.ndarray):
        if value.dtype not in (np.float32, np.float64):
            raise TypeError(f"{name} must hold float32 or float64 values, got {value.dtype}")
        return torch.from_numpy(np.ascontiguousarray(value)).to(device or "cpu")
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor or a numpy array, got {type(value).__name__}")
    if device is not None and (value.device.type != device.type
                               or device.index is not None and value.device.index != device.index):
        raise ValueError(f"{name} is on {value.device} but the device is {device}: move it explicitly")
    return value


def as_points(name: str, cloud, device: torch.device | None, finite: bool = True) -> torch.Tensor:
    """A checked ``[N, 3]`` tensor of a tensor, a float numpy array or an Open3D point cloud (see
    :func:`as_tensor`; no open3d import), finite unless ``finite`` is off."""
    if type(cloud).__module__.startswith("open3d"):
        cloud = np.asarray(cloud.points)
    return check_points(name, as_tensor(name, cloud, device), finite)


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


def check_int(name: str, value, low: int | None = None, high: int | None = None) -> int:
    """An int (Python or numpy, not a bool or a float) in ``[low, high]``."""
    if not is_int(value):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    value = int(value)
    if (low is not None and value < low) or (high is not None and value > high):
        bounds = f"in [{low}, {high}]" if low is not None and high is not None else (
            f">= {low}" if low is not None else f"<= {high}")
        raise ValueError(f"{name} must be {bounds}, got {value}")
    return value


def check_positive(name: str, value, integer: bool = False) -> float | int:
    """A finite, strictly positive number (an int when ``integer``)."""
    if integer:
        return check_int(name, value, low=1)
    if not is_number(value):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name} must be finite and > 0, got {value}")
    return value


def check_number(name: str, value, low: float, high: float) -> float:
    """A real number (not a bool) in ``[low, high]``; NaN is out of range."""
    if not is_number(value):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    if not low <= float(value) <= high:
        raise ValueError(f"{name} must be in [{low}, {high}], got {value}")
    return float(value)


def check_bool(name: str, value) -> bool:
    """A bool (Python or numpy): a string such as ``"no"`` is not one."""
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be a bool, got {type(value).__name__} {value!r}")
    return bool(value)


def check_vector3(name: str, value) -> tuple[float, float, float]:
    """3 finite numbers (a sequence, or a 1-d array or tensor): ``TypeError`` for anything but numbers,
    ``ValueError`` for another count or a NaN/inf."""
    if isinstance(value, (torch.Tensor, np.ndarray)) and value.ndim != 1:
        raise ValueError(f"{name} must be 3 numbers, got shape {tuple(value.shape)}")
    values = value.tolist() if isinstance(value, (torch.Tensor, np.ndarray)) else value
    if isinstance(values, (str, bytes)) or not isinstance(values, Sequence):
        raise TypeError(f"{name} must be a sequence of 3 numbers, got {type(value).__name__}")
    if not all(is_number(v) for v in values):
        raise TypeError(f"{name} must hold numbers, got {value!r}")
    if len(values) != 3 or not all(np.isfinite(float(v)) for v in values):
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
    return float(values[0]), float(values[1]), float(values[2])


def check_memory(what: str, nbytes: int, cause: str) -> None:
    """Refuse, before allocating, an allocation of ``nbytes`` over :data:`MEMORY_LIMIT`; ``cause`` names the
    argument that asks for it."""
    if nbytes > MEMORY_LIMIT:
        raise ValueError(f"{cause}: {what} would take {nbytes / 2**30:.3g} GiB, over the limit of "
                         f"{MEMORY_LIMIT / 2**30:.3g} GiB (kdd_warp._limits.MEMORY_LIMIT)")


def parse_device(name: str, device) -> torch.device:
    """The ``cpu`` or ``cuda[:N]`` device a string or ``torch.device`` names (not checked to be present here: a
    batch's Ray workers may hold the GPUs); ``TypeError``/``ValueError`` otherwise. The one device parser."""
    if not isinstance(device, (str, torch.device)):
        raise TypeError(f"{name} must be a str or torch.device, got {type(device).__name__}")
    try:
        parsed = torch.device(device)
    except RuntimeError:
        raise ValueError(f"{name} {device}: not a device (cpu, cuda or cuda:N)") from None
    if parsed.type not in ("cpu", "cuda"):
        raise ValueError(f"{name} {device}: only cpu and cuda devices are supported")
    return parsed


def check_device(name: str, device) -> torch.device:
    """A ``cpu`` or available ``cuda[:N]`` device (:func:`parse_device`); the ``ValueError`` says why another cannot
    run here."""
    parsed = parse_device(name, device)
    if parsed.type == "cuda":
        if not torch.cuda.is_available():
            build = "has no CUDA support" if torch.version.cuda is None else "sees no CUDA GPU"
            raise ValueError(f"{name} {device}: this torch ({torch.__version__}) {build} (CUDA is not available); "
                             "use cpu")
        if parsed.index is not None and parsed.index >= torch.cuda.device_count():
            raise ValueError(f"{name} {device}: there are {torch.cuda.device_count()} CUDA devices")
    return parsed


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
        if isinstance(lengths, np.ndarray):
            lengths = lengths.tolist()
        if isinstance(lengths, (str, bytes)) or not isinstance(lengths, (list, tuple)):
            raise TypeError(f"{name} must be an integer tensor or a list of ints, got {type(lengths).__name__}")
        for v in lengths:
            if not is_int(v):
                raise TypeError(f"{name} must hold ints, got {type(v).__name__} {v!r}")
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


def check_transform(name: str, T) -> np.ndarray:
    """A rigid 4×4 transform (numpy or torch, real entries), returned as float64 numpy: finite, its 3×3 block a
    rotation (``|RRᵀ − I| ≤ 1e-6`` entrywise, ``det R > 0``) and its bottom row ``[0, 0, 0, 1]`` (within 1e-6).
    ``TypeError`` for a non-array or a non-real dtype, ``ValueError`` otherwise."""
    array = T.detach().cpu().numpy() if isinstance(T, torch.Tensor) else T
    try:
        array = np.asarray(array)
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name} must be a 4×4 array: {err}") from None
    if array.dtype.kind not in "iuf":
        raise TypeError(f"{name} must hold real numbers, got dtype {array.dtype}")
    T = array.astype(np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must have shape (4, 4), got {T.shape}")
    if not np.isfinite(T).all():
        raise ValueError(f"{name} contains NaN or inf")
    R = T[:3, :3]
    if np.abs(R @ R.T - _EYE3).max() > TRANSFORM_TOLERANCE or np.linalg.det(R) < 0:
        raise ValueError(f"{name} must be a rigid transform (its 3×3 block is not a rotation within "
                         f"{TRANSFORM_TOLERANCE})")
    if np.abs(T[3] - _BOTTOM_ROW).max() > TRANSFORM_TOLERANCE:
        raise ValueError(f"{name} must be a rigid transform (its bottom row is {T[3].tolist()}, not [0, 0, 0, 1])")
    return T
