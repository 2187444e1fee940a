"""Gauss-Newton runs of many drives solved together on the device (``kernels/batch_odometry.py``).

:class:`BatchGaussNewton` holds one row per drive of what :class:`~.gauss_newton.DeviceGaussNewton` holds for one
(sums, pair count, transform, state), in stacked tensors, so one launch steps every drive and one host read reads
them all. A drive's iterates are those of its single run: its step is the single step, and a stopped drive's
launches are no-ops, so iterating while any drive runs changes nothing for the others.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
import warp as wp

from .. import _frame, _warp
from ..kernels import batch_odometry as B
from ..kernels import gauss_newton as K
from ..kernels import normal_equations
from .gauss_newton import MIN_PAIRS, RANK_TOL, GaussNewtonResult

SUMS = 6 * 6 + 6 + 1  # JᵀWJ, JᵀWr, χ² per drive


class BatchGaussNewton:
    """Buffers and driver of the Gauss-Newton runs of ``n`` drives on ``device``; a run involves the drives it
    names (``drives``: indices into the ``n``), and the kernels see them in that order (``runs(drives)``)."""

    def __init__(self, n: int, device: torch.device | str, check_every: int | None = None):
        self.device = torch.device(device)
        self.check_every = (1 if self.device.type == "cpu" else 4) if check_every is None else int(check_every)
        self._values = torch.zeros((n, SUMS), dtype=torch.float64, device=self.device)
        self._pairs = torch.zeros(n, dtype=torch.int32, device=self.device)
        self._transforms = torch.eye(4, dtype=torch.float64, device=self.device).repeat(n, 1, 1)
        self._states = torch.zeros((n, 3), dtype=torch.int32, device=self.device)
        self._views = [self._run_view(d) for d in range(n)]
        self._arrays: dict[tuple[int, ...], wp.array] = {}

    def _run_view(self, d: int) -> K.GaussNewtonRun:
        """Drive ``d``'s rows as the single run's :class:`~kdd_warp.kernels.gauss_newton.GaussNewtonRun`."""
        w = _warp.to_warp
        system = normal_equations.NormalEquations()
        system.H = w(self._values[d, :36].view(1, 6, 6), wp.spatial_matrixd)
        system.g = w(self._values[d, 36:42].view(1, 6), wp.spatial_vectord)
        system.chi2 = w(self._values[d, 42:])
        system.pairs = w(self._pairs[d:d + 1])
        run = K.GaussNewtonRun()
        run.system, run.transform, run.state = system, w(self._transforms[d:d + 1], wp.mat44d), w(self._states[d])
        return run

    def runs(self, drives: Sequence[int]) -> wp.array:
        """The runs of ``drives``, in that order, as a Warp array (kept for reuse)."""
        key = tuple(drives)
        if key not in self._arrays:
            if len(self._arrays) >= 64:  # drives come and go: keep the recent subsets only
                self._arrays.clear()
            self._arrays[key] = wp.array([self._views[d] for d in key], dtype=K.GaussNewtonRun,
                                         device=_warp.device_name(self.device))
        return self._arrays[key]

    def _reset(self, index: torch.Tensor, transforms: Sequence[np.ndarray]) -> None:
        """Start the runs of ``index`` at ``transforms``: state RUNNING, sums and pair counts zero."""
        self._transforms[index] = torch.as_tensor(np.stack(transforms), dtype=torch.float64).to(self.device)
        self._states[index] = 0
        self._values[index] = 0.0
        self._pairs[index] = 0

    def _index(self, drives: Sequence[int]) -> torch.Tensor:
        return torch.as_tensor(list(drives), dtype=torch.int64, device=self.device)

    def evaluate(self, launch_system: Callable[[], None], drives: Sequence[int],
                 transforms: Sequence[np.ndarray]) -> list[int]:
        """One system launch at each drive's transform, no step: the pair count of each (one host read)."""
        index = self._index(drives)
        self._reset(index, transforms)
        with _warp.scoped(self._states):
            launch_system()
        return self._pairs[index].tolist()

    def run(self, launch_system: Callable[[], None], drives: Sequence[int], inits: Sequence[np.ndarray],
            max_iterations: int, tolerance: float) -> list[GaussNewtonResult]:
        """Iterate ``launch_system()`` (one system launch over the drives' runs) and one step launch from each
        drive's ``init`` while any drive runs, at most ``max_iterations`` (< 2³¹) times; the state is read every
        ``check_every`` iterations (one host read for all) and once at the end."""
        _frame.check_iterations("max_iterations", max_iterations)
        index = self._index(drives)
        self._reset(index, inits)
        rule = K.StopRule()
        rule.min_pairs, rule.rank_tol = MIN_PAIRS, wp.float64(RANK_TOL)
        rule.tolerance, rule.max_iterations = wp.float64(tolerance), int(max_iterations)
        with _warp.scoped(self._states) as device:
            step = wp.launch(B.gauss_newton_steps, len(drives), device=device, record_cmd=True,
                             inputs=[self.runs(drives), rule])
            for it in range(1, max_iterations + 1):
                launch_system()
                step.launch()
                if it % self.check_every == 0 and not bool((self._states[index, 1] == int(K.RUNNING)).any()):
                    break
        states = self._states[index].tolist()
        transforms = self._transforms[index].cpu().numpy()
        return [GaussNewtonResult(transforms[j].copy(), it, status == int(K.CONVERGED), status == int(K.DEGENERATE),
                                  pairs) for j, (it, status, pairs) in enumerate(states)]
