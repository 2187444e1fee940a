"""Gauss-Newton with the solve and the update on the device (``kernels/gauss_newton.py``).

:class:`DeviceGaussNewton` owns the buffers a run needs (normal-equation sums, pair count, transform, state),
allocated once and reused run after run. A system kernel reads the transform and the state from them and
writes the sums; the step kernel solves and updates; the host reads the state only every ``check_every``
iterations (each read is a device synchronisation) and once at the end. Same iterates as the host loop
``T ← exp(−H⁻¹g)·T`` (``tests/test_voxel_map.py`` keeps one as the reference) up to float64 rounding.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import warp as wp

from .. import _frame, _warp
from ..kernels import gauss_newton as K

MIN_PAIRS = 6  # fewer correspondences than unknowns: degenerate
RANK_TOL = 1e-10  # smallest / largest eigenvalue of JᵀWJ below this: degenerate (e.g. one plane)


@dataclass
class GaussNewtonResult:
    transform: np.ndarray
    iterations: int
    converged: bool
    degenerate: bool
    pairs: int


class DeviceGaussNewton:
    """Buffers and driver of device-side Gauss-Newton runs on ``device``. ``H, g, chi2, pairs, transform, state``
    are the Warp views a system kernel takes (``H``/``g``/``chi2``/``pairs`` are zero when it runs).

    No CUDA graph: the system launch's arguments (source, map, cache) change every frame, so a graph would be
    captured per run for a handful of two-launch iterations, which costs more than the launches it saves."""

    def __init__(self, device: torch.device | str, check_every: int | None = None):
        self.device = torch.device(device)
        self.check_every = (1 if self.device.type == "cpu" else 4) if check_every is None else int(check_every)
        self._sums = torch.zeros(6 * 6 + 6 + 1, dtype=torch.float64, device=self.device)  # JᵀWJ, JᵀWr, χ²
        self._pairs = torch.zeros(1, dtype=torch.int32, device=self.device)
        self._transform = torch.eye(4, dtype=torch.float64, device=self.device).unsqueeze(0)
        self._state = torch.zeros(3, dtype=torch.int32, device=self.device)
        self.H = _warp.to_warp(self._sums[:36].view(1, 6, 6), wp.spatial_matrixd)
        self.g = _warp.to_warp(self._sums[36:42].view(1, 6), wp.spatial_vectord)
        self.chi2 = _warp.to_warp(self._sums[42:])
        self.pairs = _warp.to_warp(self._pairs)
        self.transform = _warp.to_warp(self._transform, wp.mat44d)
        self.state = _warp.to_warp(self._state)

    def _reset(self, transform: np.ndarray) -> None:
        """Start a run at ``transform``: state RUNNING, sums and pair count zero."""
        self._transform[0] = torch.as_tensor(transform, dtype=torch.float64)
        self._state.zero_()
        self._sums.zero_()
        self._pairs.zero_()

    def evaluate(self, launch_system: Callable[[], None], transform: np.ndarray):
        """One system launch at ``transform``, no step: ``(JᵀWJ [6, 6], JᵀWr [6], χ², pairs)`` (copies)."""
        self._reset(transform)
        with _warp.scoped(self._state):  # on CUDA: torch's stream, ordered after the fills above
            launch_system()
        sums = self._sums.clone()
        return sums[:36].view(6, 6), sums[36:42], sums[42], int(self._pairs.item())

    def run(self, launch_system: Callable[[], None], init: np.ndarray, max_iterations: int,
            tolerance: float) -> GaussNewtonResult:
        """Iterate ``launch_system()`` (one system launch on these buffers) and the step kernel from ``init``
        until convergence, degeneracy or ``max_iterations`` (< 2³¹: the step kernel takes an int32)."""
        _frame.check_iterations("max_iterations", max_iterations)
        self._reset(init)
        with _warp.scoped(self._state) as device:
            step = wp.launch(K.gauss_newton_step, 1, device=device, record_cmd=True,
                             inputs=[self.H, self.g, self.chi2, self.pairs, self.transform, self.state, MIN_PAIRS,
                                     wp.float64(RANK_TOL), wp.float64(tolerance), int(max_iterations)])
            for it in range(1, max_iterations + 1):  # two launches per iteration (the step re-zeroes the sums)
                launch_system()
                step.launch()
                if it % self.check_every == 0 and int(self._state[1]) != int(K.RUNNING):
                    break
        iterations, status, pairs = self._state.tolist()
        return GaussNewtonResult(self._transform[0].cpu().numpy().copy(), iterations, status == int(K.CONVERGED),
                                 status == int(K.DEGENERATE), pairs)
