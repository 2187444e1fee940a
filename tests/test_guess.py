"""The guess validation against constructed supports: the support margin, the doubt rule, the unexplained rule with
its hysteresis over the support median."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kdd_warp.odometry.config import ValidationConfig
from kdd_warp.odometry.guess import GuessValidation
from kdd_warp.se3 import se3_exp


def _step(x: float, yaw: float = 0.0) -> np.ndarray:
    return se3_exp(np.array([x, 0.0, 0.0, 0.0, 0.0, yaw]))


def _validation(**kwargs) -> GuessValidation:
    return GuessValidation(ValidationConfig(**kwargs))


def test_guess_needs_the_support_margin_once_there_is_a_motion_model():
    v = _validation(guess_support_margin=0.05)
    assert not v.prefers(1049, 1000, first_motion=False) and v.prefers(1051, 1000, first_motion=False)
    assert v.prefers(1001, 1000, first_motion=True) and not v.prefers(1000, 1000, first_motion=True)
    assert _validation(guess_support_margin=0.2).prefers(1201, 1000, first_motion=False)
    assert not _validation(guess_support_margin=0.2).prefers(1199, 1000, first_motion=False)


def test_doubt_rule():
    """In doubt: failed, corrected by more than doubt_correction, or support below doubt_support_ratio × the
    median of the recent supports (1 before any; then a taken first guess is not judged by its support). (The turn
    rule: the next test.)"""
    v = _validation(doubt_correction=0.5, doubt_support_ratio=0.8, support_window=5)
    guess = _step(10.0, 0.3)
    assert v.in_doubt(guess, None, 1.0, first_guess_taken=False)
    assert not v.in_doubt(guess, guess @ _step(0.49), 1.0, first_guess_taken=False)
    assert v.in_doubt(guess, guess @ _step(0.51), 1.0, first_guess_taken=False)
    assert v.in_doubt(guess, guess, 0.79, first_guess_taken=False)  # median 1 before any support
    assert not v.in_doubt(guess, guess, 0.79, first_guess_taken=True)
    assert not v.in_doubt(guess, guess, 0.81, first_guess_taken=False)
    for support in (0.9, 0.5, 0.7, 0.6, 0.8):  # median 0.7
        v.settle(support, jumps=True)
    assert v.median == pytest.approx(0.7)
    assert v.in_doubt(guess, guess, 0.8 * 0.7 - 1e-9, first_guess_taken=True)
    assert not v.in_doubt(guess, guess, 0.8 * 0.7 + 1e-9, first_guess_taken=False)


def test_a_turn_from_the_guess_is_in_doubt():
    """Turned by more than doubt_rotation (degrees) about any axis from the guess: in doubt, whatever the support
    and the translation; inf turns the rule off."""
    v = _validation(doubt_rotation=1.0)
    guess = _step(10.0, 0.3)
    for axis in range(3):
        turn = np.zeros(6)
        for angle, doubt in ((0.99, False), (1.01, True), (-1.01, True)):
            turn[3 + axis] = np.radians(angle)
            assert v.in_doubt(guess, guess @ se3_exp(turn), 1.0, first_guess_taken=False) == doubt, (axis, angle)
    turned = guess @ _step(0.3, np.radians(5.0))  # a turn and a small shift with full support
    assert v.in_doubt(guess, turned, 1.0, first_guess_taken=True)
    assert not _validation(doubt_rotation=float("inf")).in_doubt(guess, turned, 1.0, first_guess_taken=True)
    assert _validation(doubt_rotation=4.9).in_doubt(guess, turned, 1.0, first_guess_taken=True)
    assert not _validation(doubt_rotation=5.1).in_doubt(guess, turned, 1.0, first_guess_taken=True)
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ValueError, match="doubt_rotation"):
            ValidationConfig(doubt_rotation=bad)
    with pytest.raises(TypeError, match="doubt_rotation"):
        ValidationConfig(doubt_rotation="1")


def test_unexplained_sweeps_and_the_median_that_follows_them():
    """From frame 2 a support below jump_support_ratio × the median is unexplained; after one, the bar is
    doubt_support_ratio × it until a sweep reaches it. The median is over the last support_window registered
    sweeps, unexplained ones too; failed registrations and frame 0 do not count."""
    v = _validation(jump_support_ratio=0.5, doubt_support_ratio=0.8, support_window=3)
    assert not v.settle(0.1, jumps=False)  # frame 1 is never unexplained, but its support counts
    assert v.median == pytest.approx(0.1)
    v.reset()
    assert v.median == 1.0
    assert not v.settle(None, jumps=False) and v.median == 1.0  # frame 0: no registration to judge
    assert not v.settle(1.0, jumps=False)
    assert not v.settle(0.51, jumps=True)  # 0.51 ≥ 0.5 × 1
    assert v.settle(0.3, jumps=True)  # median of (1, 0.51) = 0.755: 0.3 < 0.3775
    assert v.median == pytest.approx(0.51)  # (1, 0.51, 0.3)
    assert v.settle(0.40, jumps=True)  # off the map: the bar is 0.8 × 0.51 = 0.408
    assert not v.settle(None, jumps=True)  # failed: not judged, not recorded, ends the off-map state
    assert v.median == pytest.approx(0.40)  # (0.51, 0.3, 0.40)
    assert not v.settle(0.25, jumps=True)  # back to the jump bar: 0.25 ≥ 0.5 × 0.40 (0.8 × 0.40 would flag it)
    assert v.settle(0.1, jumps=True)  # median (0.3, 0.4, 0.25) = 0.3: 0.1 < 0.15
    assert not v.settle(0.25, jumps=True)  # median (0.4, 0.25, 0.1) = 0.25: 0.25 ≥ 0.8 × 0.25: mapping resumes
