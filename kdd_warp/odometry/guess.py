"""The guess validation: a registration judged by its map support (the share of its points near the map)."""

from __future__ import annotations

import math
import statistics

import numpy as np

from ..se3 import rotation_angle
from .config import ValidationConfig


class GuessValidation:
    """Three rules over support shares and the median of the last ``support_window`` registered sweeps' (1 before
    any), with the thresholds of :class:`~.config.ValidationConfig`:

    - :meth:`prefers`: a front-end guess replaces the constant-velocity prediction when it puts more points within
      ``guess_support_radius`` of the map, by the factor ``1 + guess_support_margin`` once there is a motion model;
    - :meth:`in_doubt`: a registration failed, moved more than ``doubt_correction`` from its guess, turned more
      than ``doubt_rotation`` degrees from it, or has less support than ``doubt_support_ratio`` × the median;
    - :meth:`settle`: once a motion model exists, a sweep whose best support is below ``jump_support_ratio`` × the
      median (after an unexplained sweep: ``doubt_support_ratio`` × it) is unexplained; every registered sweep's
      support joins the median, unexplained ones too, so the median follows a support that stays low.
    """

    def __init__(self, config: ValidationConfig):
        self.margin = config.guess_support_margin
        self.doubt_correction = config.doubt_correction
        self.doubt_rotation = math.radians(config.doubt_rotation)
        self.doubt_ratio = config.doubt_support_ratio
        self.jump_ratio = config.jump_support_ratio
        self.window = config.support_window
        self.reset()

    def reset(self) -> None:
        self._supports: list[float] = []  # support shares of the last `window` registered sweeps
        self._off_map = False  # the last judged sweep was unexplained: the map no longer matches the sensor

    @property
    def median(self) -> float:
        """The median support share of the recent registered sweeps (1 before any)."""
        return statistics.median(self._supports) if self._supports else 1.0  # (numpy's is slow on a short list)

    def prefers(self, guess_support: int, prediction_support: int, first_motion: bool) -> bool:
        """Whether the front-end guess, with ``guess_support`` points near the map, beats the prediction's
        ``prediction_support``: by any gain for the first motion (no model to beat), else by the margin."""
        margin = 0.0 if first_motion else self.margin
        return guess_support > (1.0 + margin) * prediction_support

    def in_doubt(self, guess: np.ndarray, pose: np.ndarray | None, support: float, first_guess_taken: bool) -> bool:
        """Whether the registration from ``guess`` to ``pose`` (None: failed) with ``support`` is in doubt. Before
        any support is recorded (frame 1: a sweep's support on the map of one sweep is lower than later on, as the
        rings of a spinning LiDAR move with it) a taken first guess is not judged by its support."""
        if pose is None:
            return True
        correction = np.linalg.inv(guess) @ pose
        if np.linalg.norm(correction[:3, 3]) > self.doubt_correction:
            return True
        if rotation_angle(correction[:3, :3]) > self.doubt_rotation:
            return True
        if not self._supports and first_guess_taken:
            return False
        return support < self.doubt_ratio * self.median

    def settle(self, support: float | None, jumps: bool) -> bool:
        """The verdict on a sweep's best registration (``support`` None: it failed, or there was no map to register
        onto): whether it is unexplained, which only a sweep that ``jumps`` can be (from frame 2, once a motion model
        exists). Records the support for the median."""
        floor = self.doubt_ratio if self._off_map else self.jump_ratio
        unexplained = support is not None and jumps and support < floor * self.median
        self._off_map = unexplained
        if support is not None:
            self._supports = (self._supports + [support])[-self.window:]
        return unexplained
