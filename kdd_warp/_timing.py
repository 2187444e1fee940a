"""The stage timer: wall seconds of a block added to a timings dict."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def stage(timings: dict[str, float], name: str) -> Iterator[None]:
    """Add the block's wall time (seconds) to ``timings[name]`` (0 if absent), also when it raises."""
    start = time.perf_counter()
    try:
        yield
    finally:
        timings[name] = timings.get(name, 0.0) + time.perf_counter() - start
