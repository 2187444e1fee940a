"""Warp set-up and the torch <-> Warp bridge.

Warp is configured to stay quiet and is initialised on first use. Every op hands its torch tensors to
Warp zero-copy (:func:`to_warp`, :func:`to_arg`) and launches on the tensor's own device; on CUDA the launch runs on
torch's current stream so no extra synchronisation is needed.
"""

from __future__ import annotations

import contextlib
import gc
import os
import sys
from collections.abc import Callable

import numpy as np
import torch
import warp as wp

wp.config.log_level = wp.LOG_ERROR

_TORCH_TO_WARP = {
    torch.float32: wp.float32,
    torch.float64: wp.float64,
    torch.int32: wp.int32,
    torch.int64: wp.int64,
    torch.uint8: wp.uint8,
    torch.bool: wp.bool,
}
_initialised = False


def init() -> None:
    """Initialise Warp once, quietly: without a CUDA driver, Warp's native warning about it is muted."""
    global _initialised
    if _initialised:
        return
    _initialised = True
    if torch.cuda.is_available():
        wp.init()
        return
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 2)
            wp.init()
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def device_name(device: str | torch.device) -> str:
    """The Warp device name (``"cpu"`` or ``"cuda:N"``) of a torch-style device (``"cpu"``, ``"cuda"``, ``"cuda:N"``;
    bare ``"cuda"`` is torch's current CUDA device)."""
    d = torch.device(device)
    if d.type == "cpu":
        return "cpu"
    if d.type == "cuda":
        return f"cuda:{d.index if d.index is not None else torch.cuda.current_device()}"
    raise ValueError(f"unsupported device {d}: kdd_warp runs on cpu or cuda")


def default_host_device() -> str:
    """``"cpu"``, or ``"cuda:0"`` where this Warp build has no CPU back-end (the GPU machine's CUDA-only bundle):
    the device of work whose result goes to the host anyway (e.g. ray-casting a synthetic scan)."""
    init()
    return "cpu" if wp.is_cpu_available() else "cuda:0"


def device_of(t: torch.Tensor) -> str:
    """The Warp device name of a tensor's device (``"cpu"`` or ``"cuda:N"``)."""
    return device_name(t.device)


_devices: dict[torch.device, wp.Device] = {}  # torch devices as Warp's (``wp.get_device`` costs a lookup a call)


def _warp_device(d: torch.device) -> wp.Device:
    known = _devices.get(d)
    if known is None:
        known = _devices[d] = wp.get_device(device_name(d))
    return known


def to_warp(t: torch.Tensor, dtype=None) -> wp.array:
    """Zero-copy Warp view of a tensor (made contiguous first); ``dtype`` may be a vector type (e.g. ``wp.vec3``),
    which takes the tensor's trailing dimensions. The view keeps the tensor alive. Made with ``wp.array(ptr=...)``
    straight away: ``wp.from_torch``'s general path (strides, gradients, storage capacity) costs ~2.4× more host
    time, and a view is made for every launch argument of a struct."""
    init()
    if t.numel() == 0:  # torch may give empty tensors strides Warp rejects
        t = torch.empty(t.shape, dtype=t.dtype, device=t.device)
        return wp.from_torch(t, dtype=dtype, requires_grad=False)
    if not t.is_contiguous():
        t = t.contiguous()
    scalar = _TORCH_TO_WARP.get(t.dtype)
    if scalar is None:
        raise TypeError(f"a {t.dtype} tensor has no Warp view here (dtypes: {', '.join(map(str, _TORCH_TO_WARP))})")
    dtype = scalar if dtype is None else dtype
    inner = getattr(dtype, "_shape_", ())  # a vector or matrix type's trailing dimensions
    if getattr(dtype, "_wp_scalar_type_", dtype) is not scalar or tuple(t.shape[t.ndim - len(inner):]) != inner:
        raise TypeError(f"a {tuple(t.shape)} {t.dtype} tensor is not an array of {wp.types.type_repr(dtype)}")
    view = wp.array(ptr=t.data_ptr(), dtype=dtype, shape=tuple(t.shape[:t.ndim - len(inner)]) or (1,),
                    device=_warp_device(t.device), copy=False)
    view._tensor = t  # as wp.from_torch keeps it: the view does not own the memory
    return view


def to_arg(t: torch.Tensor, dtype=None):
    """A launch argument over a contiguous tensor, cheaper to make than :func:`to_warp`'s view: Warp's array
    descriptor (``wp.from_torch(..., return_ctype=True)``), for a concrete (non-generic) kernel's ``wp.launch``
    only. It does not keep the tensor alive: the caller holds it until the launch is queued."""
    init()
    if t.numel() == 0 or not t.is_contiguous():
        return to_warp(t, dtype)
    return wp.from_torch(t, dtype=_TORCH_TO_WARP[t.dtype] if dtype is None else dtype, requires_grad=False,
                         return_ctype=True)


_streams: dict[tuple[int, int], wp.Stream] = {}  # torch's CUDA streams as Warp streams (~10 scopes a sweep)


def current_stream(device_index: int) -> wp.Stream:
    """The Warp stream over torch's current CUDA stream on device ``device_index``, made once per device and handle
    (``torch.cuda.current_stream`` and ``wp.stream_from_torch`` cost ~15 µs a call): a wrapper that neither owns
    the stream nor keeps it alive (a handle torch hands out again belongs to a live stream)."""
    key = (device_index, torch._C._cuda_getCurrentRawStream(device_index))
    known = _streams.get(key)
    if known is None:
        known = _streams[key] = wp.Stream(wp.get_device(f"cuda:{device_index}"), cuda_stream=key[1])
    return known


class scoped:  # used as a function: ``with scoped(t) as device:``
    """Run Warp launches on ``t``'s device and, on CUDA, on torch's current stream; ``as`` gives the Warp device.
    A class, not a generator, and a scope inside one on the same stream switches nothing (two API calls fewer): the
    odometry's sweep enters one and ~10 within it."""

    __slots__ = ("device", "_stream")

    def __init__(self, t: torch.Tensor):
        init()
        self._stream = None
        if t.device.type == "cpu":
            self.device = "cpu"
            return
        stream = current_stream(t.get_device())
        self.device = stream.device.alias
        if stream.device.stream is not stream:  # inside a scope on that stream already: nothing to switch
            self._stream = wp.ScopedStream(stream)

    def __enter__(self) -> str:
        if self._stream is not None:
            self._stream.__enter__()
        return self.device

    def __exit__(self, *exc) -> None:
        if self._stream is not None:
            self._stream.__exit__(*exc)


class Staged:
    """A device tensor the host writes without a stream synchronisation: on CUDA the values go through a pinned twin
    (a copy from pageable memory waits for the stream) and copy asynchronously, in stream order; a write first waits
    for the previous copy (an event, normally long done) so it never overwrites values still in flight."""

    def __init__(self, shape: tuple[int, ...], dtype: torch.dtype, device: torch.device):
        self.device = torch.device(device)
        self.tensor = torch.zeros(shape, dtype=dtype, device=self.device)
        cuda = self.device.type == "cuda"
        self._host = torch.zeros(shape, dtype=dtype, pin_memory=cuda) if cuda else self.tensor
        self._values = self._host.numpy()  # the host values, written through numpy (no torch op)
        self._copied = torch.cuda.Event() if cuda else None

    def write(self, values) -> torch.Tensor:
        """Set the tensor to ``values`` (array-like of its shape, or a scalar) and return it."""
        if self._copied is not None:
            self._copied.synchronize()
        self._values[...] = values
        if self._copied is not None:
            self.tensor.copy_(self._host, non_blocking=True)
            self._copied.record()
        return self.tensor


def count_slot(slot: torch.Tensor) -> torch.Tensor:
    """A 1-element float64 ``slot`` of a :class:`Staged` tensor as the 1-element int32 count its first four bytes
    hold, so a count travels in the same staged copy as the float64 values beside it (:func:`pack_count`)."""
    return slot.view(torch.int32)[:1]


def pack_count(slot: np.ndarray, n: int) -> None:
    """Write ``n`` into the host values' 1-element float64 ``slot`` as :func:`count_slot` reads it."""
    slot.view(np.int32)[:] = n, 0


class Readback:
    """A device tensor the host reads in one copy: on CUDA into a pinned twin, then a wait for that copy alone (an
    event after it), so work queued behind the copy may still run."""

    def __init__(self, shape: tuple[int, ...], dtype: torch.dtype, device: torch.device):
        self.device = torch.device(device)
        self.tensor = torch.zeros(shape, dtype=dtype, device=self.device)
        cuda = self.device.type == "cuda"
        self._host = torch.zeros(shape, dtype=dtype, pin_memory=True) if cuda else self.tensor
        self._copied = torch.cuda.Event() if cuda else None

    def read(self) -> np.ndarray:
        """The tensor's values (a numpy copy), once the work queued before on the current stream is done."""
        self.queue()
        return self.values()

    def queue(self) -> None:
        """Queue the copy to the host behind the work queued so far on the current stream; no wait."""
        if self._copied is not None:
            self._host.copy_(self.tensor, non_blocking=True)
            self._copied.record()

    def values(self) -> np.ndarray:
        """The values the last :meth:`queue` copied (a numpy copy), once that copy is done (on the CPU, where there
        is none, the tensor as it is)."""
        if self._copied is not None:
            self._copied.synchronize()
        return self._host.numpy().copy()


def capture(device: str, body: Callable[[], None], modules: tuple = ()) -> wp.Graph:
    """The Warp work ``body()`` issues on Warp ``device``, captured as a graph for ``wp.capture_launch`` (on CUDA on a
    side stream: torch's legacy default stream cannot capture). The kernel ``modules`` it launches are loaded first
    (a module cannot load during a capture; a recorded launch has loaded its own)."""
    for module in modules:
        wp.load_module(module, device=device)
    stream = None if device == "cpu" else wp.Stream(device)
    collecting = gc.isenabled()
    gc.disable()  # a collection during a capture may free CUDA memory or graphs, which aborts the capture
    try:
        with contextlib.ExitStack() as scope:
            if stream is not None:
                scope.enter_context(wp.ScopedStream(stream))
            recording = scope.enter_context(wp.ScopedCapture(device=device, stream=stream, force_module_load=False))
            body()
    finally:
        if collecting:
            gc.enable()
    return recording.graph


def to_device(values, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """Host values (array-like or a tensor) as a tensor of ``dtype`` on ``device``, queued on the stream: torch's
    blocking host-to-device copy (``torch.tensor(..., device=...)``, ``.to(device)``) synchronises the stream, while
    a queued copy from pageable memory is staged before the call returns."""
    return torch.as_tensor(values, dtype=dtype).to(device, non_blocking=True)


def to_host(*tensors: torch.Tensor) -> list[torch.Tensor]:
    """CPU copies of device tensors with one stream synchronisation in all (pinned, asynchronous copies)."""
    if not tensors or tensors[0].device.type != "cuda":
        return [t.clone() for t in tensors]
    host = [torch.empty(t.shape, dtype=t.dtype, pin_memory=True) for t in tensors]
    for h, t in zip(host, tensors, strict=True):
        h.copy_(t, non_blocking=True)
    wp.synchronize_stream(current_stream(tensors[0].get_device()))
    return host


def vec3_type(dtype: torch.dtype):
    """The Warp 3-vector type matching a float tensor dtype."""
    return wp.vec3d if dtype == torch.float64 else wp.vec3f


def kernel_loads() -> int:
    """How many Warp module executables this process has loaded: it grows when a launch first needs a module
    (compiled on a first run, read from the kernel cache after); 0 where Warp's internals differ (pinned: 1.20.1)."""
    try:
        from warp._src.context import user_modules
    except ImportError:
        return 0
    return sum(len(module.execs) for module in list(user_modules.values()))


def kernel_cache_stamp() -> int:
    """The modification time (ns) of Warp's kernel cache folder: it changes when a compilation starts writing there
    (a cached module is only read)."""
    init()
    try:
        return os.stat(wp.config.kernel_cache_dir).st_mtime_ns
    except (OSError, TypeError):
        return 0
