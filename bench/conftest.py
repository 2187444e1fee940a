"""Benchmark helpers: cloud generators from tests/, and a closing table of ratios per group.

Within each pytest-benchmark group the first benchmark whose name contains ``kdd_warp`` is the
reference; every other entry is reported as ``its median / kdd_warp's median`` (> 1: kdd_warp faster).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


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
