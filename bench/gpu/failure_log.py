"""A pytest plugin for the GPU run: every failing test, with its first error line, appended to
``$FAILURE_LOG`` the moment it is reported (so a run cut short still names what failed), and a last line of
counts. Load with ``-p failure_log`` (``bench/gpu`` on ``PYTHONPATH``)."""

from __future__ import annotations

import os
from collections import Counter

_counts: Counter[str] = Counter()
_controller = True  # False in an xdist worker: the controller logs the reports it receives from the workers


def pytest_configure(config) -> None:
    global _controller
    _controller = not hasattr(config, "workerinput")


def _write(line: str) -> None:
    path = os.environ.get("FAILURE_LOG")
    if path:
        with open(path, "a") as f:
            f.write(line + "\n")


def _first_error_line(report) -> str:
    crash = getattr(report.longrepr, "reprcrash", None)
    text = crash.message if crash is not None else str(report.longrepr)
    return next((line.strip() for line in text.splitlines() if line.strip()), "(no message)")


def pytest_runtest_logreport(report) -> None:
    if not _controller:
        return
    if report.when == "call" or (report.when == "setup" and report.outcome != "passed"):
        _counts[report.outcome] += 1  # one count per test: its call, or the setup that skipped or failed it
    elif report.outcome == "failed":
        _counts["teardown errors"] += 1
    if report.outcome == "failed":
        _write(f"FAILED {report.nodeid} ({report.when}): {_first_error_line(report)}")


def pytest_sessionfinish(session, exitstatus) -> None:
    if _controller:
        _write(f"# {dict(_counts)} exit status {int(exitstatus)}")
