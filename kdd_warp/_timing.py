"""The stage timer: wall seconds of a block added to a timings dict."""

from __future__ import annotations

import time


class stage:  # used as a function: ``with stage(timings, "icp"):``
    """Add the block's wall time (seconds) to ``timings[name]`` (0 if absent), also when it raises. A class, not a
    generator: the odometry's hot path enters a dozen a sweep."""

    __slots__ = ("timings", "name", "start")

    def __init__(self, timings: dict[str, float], name: str):
        self.timings, self.name = timings, name

    def __enter__(self) -> None:
        self.start = time.perf_counter()

    def __exit__(self, *exc) -> None:
        self.timings[self.name] = self.timings.get(self.name, 0.0) + time.perf_counter() - self.start
