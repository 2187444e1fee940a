"""The sweep context of ``register_frame``: a sweep's phase, what it carries, and the registrations that compete."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import numpy as np
import torch

from ..structures.sweep import SweepClouds

Guess = Literal["constant_velocity", "ransac"]


class Phase(NamedTuple):
    """The odometry's frame number (sweeps since the first usable one) and what it means; the one place the
    pipeline reads it."""

    frame: int
    start: bool  # frame 0: the first usable sweep; empty map, no previous sweep, its pose is the start
    first_motion: bool  # frame 1: no motion model yet; the first front-end guesses, sweep 0 is deskewed again
    bootstrap: bool  # frames 1 to bootstrap_frames: registered scan-to-scan onto the previous sweep
    target: bool  # frames 0 to bootstrap_frames - 1: the sweep is the next bootstrap registration's target
    moving: bool  # frame 2 on: a motion model exists (a lone correction is a jump; a low support is unexplained)

    @classmethod
    def of(cls, frame: int, bootstrap_frames: int) -> Phase:
        return cls(frame, frame == 0, frame == 1, 1 <= frame <= bootstrap_frames, frame < bootstrap_frames,
                   frame >= 2)


@dataclass
class Candidate:
    """One registration that competes for a sweep: its ``guess`` (which motion ``start`` came from) and the
    sweep's ``clouds`` deskewed with that motion; registering it sets ``pose`` (None: failed), the ICP summary,
    the ``support`` share and, at frame 1 with timestamps, ``first_sweep`` (sweep 0 deskewed with the first
    motion: the map's new content if this registration is taken)."""

    guess: Guess
    start: np.ndarray
    clouds: SweepClouds
    pose: np.ndarray | None = None
    support: float = 0.0
    iterations: int = 0
    inliers: int = 0
    degenerate: bool = False
    first_sweep: torch.Tensor | None = None


@dataclass
class Sweep:
    """A sweep in ``register_frame``: its ``index`` (every call counts), ``phase``, points and timestamps on the
    device, the ``last`` pose, the constant-velocity ``prediction``, the adaptive threshold's ``sigma``, its
    preprocessed ``clouds``, what the front-end policy did (``front_end`` names, ``ransac_inliers``, ``doubt``)
    and the stage ``timings``."""

    index: int
    phase: Phase
    points: torch.Tensor
    stamps: torch.Tensor | None
    last: np.ndarray
    prediction: np.ndarray
    sigma: float
    clouds: SweepClouds | None = None
    front_end: str = ""
    ransac_inliers: int = 0
    doubt: bool = False
    timings: dict[str, float] = field(
        default_factory=lambda: dict.fromkeys(("preprocess", "front_end", "icp", "update"), 0.0))
