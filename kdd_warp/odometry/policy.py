"""The front-end policy: when a front-end guesses a sweep's motion, and which guess a registration starts from.

The constant-velocity prediction goes first; a front-end (scan-to-scan keypoint RANSAC, :mod:`.frontend`) guesses
before the registration for the first motion (frame 1: no velocity yet) and, with the ``"always"`` schedule, on
every sweep. With the ``"doubt"`` schedule a registration in doubt (:meth:`~.guess.GuessValidation.in_doubt`) asks
the mode's front-end for a second opinion, which is registered too when its guess is preferred, and the
better-supported registration is kept. A front-end guess is preferred when the sweep, deskewed again with its
motion, puts more registration points near the map (:meth:`~.guess.GuessValidation.prefers`).
"""

from __future__ import annotations

from collections.abc import Callable

from .._timing import stage
from ..structures.sweep import ScanPreprocessor
from ..structures.voxel_map import VoxelHashMap
from .context import Candidate, Sweep
from .frontend import FrontEnd
from .guess import GuessValidation

Register = Callable[[Sweep, Candidate], Candidate]


class FrontEndPolicy:
    """The schedule (``"doubt"`` or ``"always"``), the mode's ``front_end`` (None in ``"icp"`` mode), the first
    motion's ``first_front_end`` and the guess ``validation``; ``preprocess`` deskews a sweep again with a
    front-end's motion, ``voxel_map`` measures support within ``support_radius``."""

    def __init__(self, schedule: str, front_end: FrontEnd | None, first_front_end: FrontEnd,
                 validation: GuessValidation, preprocess: ScanPreprocessor, voxel_map: VoxelHashMap,
                 support_radius: float):
        self.schedule = schedule
        self.front_end, self.first_front_end = front_end, first_front_end
        self.validation = validation
        self.preprocess, self.map, self.support_radius = preprocess, voxel_map, support_radius

    def reset(self) -> None:
        for part in {id(p): p for p in (self.front_end, self.first_front_end, self.validation) if p}.values():
            part.reset()

    def observe(self, sweep: Sweep) -> None:
        """Front-ends see every usable sweep (they describe one only when asked for a motion); the first motion's
        only sweeps 0 and 1."""
        if self.front_end is not None:
            self.front_end.observe(sweep.clouds)
        if self.first_front_end is not self.front_end and sweep.phase.frame <= 1:
            self.first_front_end.observe(sweep.clouds)

    def replace(self, sweep: Sweep, taken: Candidate) -> None:
        """The taken registration deskewed the sweep again: the front-end keeps the sweep as registered."""
        if taken.clouds is not sweep.clouds and self.front_end is not None:
            self.front_end.replace(taken.clouds)

    def early(self, sweep: Sweep) -> FrontEnd | None:
        """The front-end that guesses before the registration: the first motion's at frame 1, the mode's on every
        sweep with the ``"always"`` schedule; None otherwise."""
        if sweep.phase.first_motion:
            return self.first_front_end
        if self.front_end is not None and self.schedule == "always":
            return self.front_end
        return None

    def guess(self, sweep: Sweep) -> Candidate:
        """The first registration's start: the early front-end's guess where it is preferred, else the
        prediction."""
        early = self.early(sweep)
        return self._prediction(sweep) if early is None else self._front_end_guess(early, sweep)

    def second_opinion(self, sweep: Sweep, best: Candidate, register: Register) -> Candidate:
        """``best`` in doubt (not judged at frame 0, in ``"icp"`` mode or when the mode's front-end guessed
        already): the front-end's guess, if preferred, is registered too; the better-supported one is kept."""
        judged = self.front_end is not None and not sweep.phase.start and self.early(sweep) is not self.front_end
        if not judged or not self.validation.in_doubt(best.start, best.pose, best.support,
                                                      first_guess_taken=best.guess == "ransac"):
            return best
        sweep.doubt = True
        other = self._front_end_guess(self.front_end, sweep)
        if other.guess != "ransac" or best.guess == "ransac":
            return best
        other = register(sweep, other)
        if other.pose is not None and (best.pose is None or other.support > best.support):
            return other
        return best

    def judge(self, sweep: Sweep, best: Candidate) -> bool:
        """Whether the sweep's best registration is unexplained (see :meth:`~.guess.GuessValidation.settle`)."""
        support = None if best.pose is None or sweep.phase.start else best.support
        return self.validation.settle(support, jumps=sweep.phase.moving)

    @staticmethod
    def _prediction(sweep: Sweep) -> Candidate:
        return Candidate("constant_velocity", sweep.prediction, sweep.clouds)

    def _front_end_guess(self, front_end: FrontEnd, sweep: Sweep) -> Candidate:
        """``front_end``'s motion and the sweep deskewed with it, when the validation prefers it to the prediction
        by their support; else the prediction. Its time adds to the sweep's ``front_end`` stage."""
        sweep.front_end = "+".join(filter(None, (sweep.front_end, front_end.name)))
        with stage(sweep.timings, "front_end"):
            motion, sweep.ransac_inliers = front_end.motion()
            if motion is None:
                return self._prediction(sweep)
            pose = sweep.last @ motion
            first_motion = sweep.phase.first_motion  # no model to beat; the bootstrap deskews sweeps 0 and 1 itself
            moved = sweep.clouds if first_motion or sweep.stamps is None else self.preprocess(sweep.points,
                                                                                              sweep.stamps, motion)
            if self.validation.prefers(self.map.support(moved.source, pose, self.support_radius),
                                       self.map.support(sweep.clouds.source, sweep.prediction, self.support_radius),
                                       first_motion):
                return Candidate("ransac", pose, moved)
            return self._prediction(sweep)
