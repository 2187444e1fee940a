"""Benchmark helpers: cloud generators from tests/, the device parameter, synchronised timing, and a closing table
of ratios per group.

Kernel benchmarks take the ``device`` fixture: ``cpu``, plus ``cuda`` when torch sees a GPU
(``KDD_WARP_BENCH_DEVICES=cuda`` picks them explicitly), and time through the ``timed`` fixture, which
synchronises CUDA inside the timed call (so a round covers the work it queued) and files CUDA rounds under the
group name plus ``" [cuda]"``. Within each pytest-benchmark group the first benchmark whose name contains
``kdd_warp`` is the reference; every other entry is reported as ``its median / kdd_warp's median`` (> 1: kdd_warp
faster).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

DEVICES = os.environ.get("KDD_WARP_BENCH_DEVICES", "cpu" + (",cuda" if torch.cuda.is_available() else "")).split(",")
CPU_ROUNDS = {"rounds": 5, "warmup_rounds": 1, "iterations": 1}
CUDA_ROUNDS = {"rounds": 30, "warmup_rounds": 3, "iterations": 1}  # the warm-up rounds load the kernel modules


@pytest.fixture(params=DEVICES)
def device(request) -> str:
    return request.param


@pytest.fixture
def timed(benchmark, device) -> Callable[..., object]:
    """``timed(fn, *args, **kwargs)``: ``benchmark.pedantic`` of ``fn(*args, **kwargs)`` on ``device``, each
    round ending in ``torch.cuda.synchronize()`` on CUDA (5 rounds on the CPU, 30 on CUDA, after warm-up)."""

    def run(fn: Callable[..., object], *args, **kwargs):
        if device == "cpu":
            return benchmark.pedantic(fn, args=args, kwargs=kwargs, **CPU_ROUNDS)
        benchmark.group = f"{benchmark.group or benchmark.name} [{device}]"

        def synchronised():
            out = fn(*args, **kwargs)
            torch.cuda.synchronize()
            return out

        return benchmark.pedantic(synchronised, **CUDA_ROUNDS)

    return run


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    session = getattr(config, "_benchmarksession", None)
    if session is None or not session.benchmarks:
        return
    groups: dict[str, list] = {}
    for bench in session.benchmarks:
        if bench.stats is not None and bench.stats.rounds:
            groups.setdefault(bench.group or "", []).append(bench)
    terminalreporter.section("ratios (median / kdd_warp median)")
    for group, items in groups.items():
        ours = next((b for b in items if "kdd_warp" in b.name), None)
        if ours is None:
            continue
        base = ours.stats.median
        for b in items:
            terminalreporter.write_line(
                f"{group:40s} {b.name:60s} {b.stats.median * 1e3:10.2f} ms  x{b.stats.median / base:6.2f}"
            )
