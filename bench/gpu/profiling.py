"""What the GPU profiles share: a ``torch.profiler`` run's kernels and runtime calls as tables, and synchronised
wall timers patched around named library calls.

``torch.profiler`` sees Warp's kernels too (CUPTI). Timers synchronise the device (when there is one) before and
after each call, so a call's milliseconds include the GPU work it queued (and what was queued before it is not
charged to it).
"""

from __future__ import annotations

import statistics
import time
from collections import Counter, defaultdict
from collections.abc import Callable

import torch


def _sync() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def profiled(work: Callable[[], None]) -> tuple[torch.profiler.profile, float]:
    """Run ``work`` under ``torch.profiler`` (CPU + CUDA), synchronised: the profile and the wall seconds."""
    activities = [torch.profiler.ProfilerActivity.CPU, torch.profiler.ProfilerActivity.CUDA]
    _sync()
    with torch.profiler.profile(activities=activities) as prof:
        start = time.perf_counter()
        work()
        _sync()
        seconds = time.perf_counter() - start
    return prof, seconds


def print_tables(prof: torch.profiler.profile, n: int, what: str, kernels: int = 20, calls: int = 12) -> float:
    """Print, per ``what`` (``n`` of them profiled), the GPU busy time, kernels, syncs, copies and launches, then
    the kernels and the runtime calls that take most; returns the GPU busy microseconds per ``what``."""
    count, kernel_us, runtime, runtime_us = Counter(), defaultdict(float), Counter(), defaultdict(float)
    for event in prof.events():
        if "CUDA" in str(getattr(event, "device_type", "")) and event.device_time_total > 0:
            count[event.name] += 1
            kernel_us[event.name] += event.device_time_total
        elif event.name.startswith(("cuda", "cu")):
            runtime[event.name] += 1
            runtime_us[event.name] += event.cpu_time_total
    busy = sum(kernel_us.values()) / n
    syncs = sum(v for k, v in runtime.items() if "Synchronize" in k)
    copies = sum(v for k, v in runtime.items() if "Memcpy" in k)
    launches = runtime.get("cudaLaunchKernel", 0) + runtime.get("cuLaunchKernel", 0)
    print(f"per {what}: GPU busy {busy / 1e3:.3f} ms in {sum(count.values()) / n:.1f} kernels/copies; "
          f"{syncs / n:.1f} synchronise calls, {copies / n:.1f} memcpy calls, {launches / n:.1f} kernel launches")
    print(f"GPU time by kernel, per {what} (us, count):")
    for name, us in sorted(kernel_us.items(), key=lambda kv: -kv[1])[:kernels]:
        print(f"  {us / n:8.1f} us  {count[name] / n:5.1f}x  {name[:90]}")
    print(f"runtime calls, per {what} (host us, count):")
    for name, us in sorted(runtime_us.items(), key=lambda kv: -kv[1])[:calls]:
        print(f"  {us / n:8.1f} us  {runtime[name] / n:5.1f}x  {name}")
    return busy


class SyncedTimers:
    """Synchronised wall timers around attributes of modules or classes, by ``label``: ``patch(owner, name)``
    wraps ``owner.name``; ``restore()`` puts every original back; ``ms`` holds each label's call times."""

    def __init__(self):
        self.ms: dict[str, list[float]] = defaultdict(list)
        self._originals: list[tuple[object, str, object]] = []

    def patch(self, owner: object, name: str, label: str | None = None) -> None:
        original = getattr(owner, name)
        label = label or name

        def timed(*args, **kwargs):
            _sync()
            start = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                _sync()
                self.ms[label].append(1e3 * (time.perf_counter() - start))

        self._originals.append((owner, name, original))
        setattr(owner, name, timed)

    def restore(self) -> None:
        for owner, name, original in reversed(self._originals):
            setattr(owner, name, original)
        self._originals.clear()

    def summary(self) -> str:
        """``label n× median ms (total ms)`` per label, in patch order."""
        return ", ".join(f"{k} {len(v)}× {statistics.median(v):.2f} ms ({sum(v):.1f})" for k, v in self.ms.items())
