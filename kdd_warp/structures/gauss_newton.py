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
from typing import NamedTuple

import numpy as np
import torch
import warp as wp

from .. import _frame, _warp
from ..kernels import gauss_newton as K
from ..kernels import normal_equations

MIN_PAIRS = 6  # fewer correspondences than unknowns: degenerate
RANK_TOL = 1e-10  # smallest / largest eigenvalue of JᵀWJ below this: degenerate (e.g. one plane)
CUDA_THREADS = 8192  # a system kernel's threads on CUDA at most (each reduces a strided subset of the pairs)


def system_threads(n: int, device: str) -> int:
    """Threads of a system kernel over ``n`` pairs on Warp ``device``: one on the CPU (Warp runs one anyway),
    ``min(n, CUDA_THREADS)`` on CUDA."""
    return 1 if device == "cpu" else min(n, CUDA_THREADS)


class NormalEquations(NamedTuple):
    """Gauss-Newton normal equations, float64 tensors: ``H = JᵀWJ [6, 6]``, ``g = JᵀWr [6]``, ``chi2 = Σ w·e²``
    (0-d); the step is ``ξ = −H⁻¹g``."""

    H: torch.Tensor
    g: torch.Tensor
    chi2: torch.Tensor


class System(NamedTuple):
    """:class:`NormalEquations` of one system launch and the number of pairs it matched."""

    H: torch.Tensor
    g: torch.Tensor
    chi2: torch.Tensor
    pairs: int


class SystemSums:
    """Zeroed float64 sums ``JᵀWJ, JᵀWr, χ²`` and the int32 pair count on ``device``; ``view`` is the kernels'
    :class:`~kdd_warp.kernels.normal_equations.NormalEquations` over them (zero-copy)."""

    def __init__(self, device: torch.device):
        self._values = torch.zeros(6 * 6 + 6 + 1, dtype=torch.float64, device=device)  # JᵀWJ, JᵀWr, χ²
        self._pairs = torch.zeros(1, dtype=torch.int32, device=device)
        self.view = normal_equations.NormalEquations()
        self.view.H = _warp.to_warp(self._values[:36].view(1, 6, 6), wp.spatial_matrixd)
        self.view.g = _warp.to_warp(self._values[36:42].view(1, 6), wp.spatial_vectord)
        self.view.chi2 = _warp.to_warp(self._values[42:])
        self.view.pairs = _warp.to_warp(self._pairs)

    def zero_(self) -> None:
        self._values.zero_()
        self._pairs.zero_()

    def read(self) -> System:
        """The sums as fresh tensors, and the pair count."""
        values = self._values.clone()
        return System(values[:36].view(6, 6), values[36:42], values[42], int(self._pairs.item()))


@dataclass
class GaussNewtonResult:
    transform: np.ndarray
    iterations: int
    converged: bool
    degenerate: bool
    pairs: int


class DeviceGaussNewton:
    """Buffers and driver of device-side Gauss-Newton runs on ``device``. ``buffers`` is the
    :class:`~kdd_warp.kernels.gauss_newton.GaussNewtonRun` a system kernel takes (its sums are zero when it runs).

    No CUDA graph: the system launch's arguments (source, map, cache) change every frame, so a graph would be
    captured per run for a handful of two-launch iterations, which costs more than the launches it saves."""

    def __init__(self, device: torch.device | str, check_every: int | None = None):
        self.device = torch.device(device)
        self.check_every = (1 if self.device.type == "cpu" else 4) if check_every is None else int(check_every)
        self._sums = SystemSums(self.device)
        self._transform = torch.eye(4, dtype=torch.float64, device=self.device).unsqueeze(0)
        self._state = torch.zeros(3, dtype=torch.int32, device=self.device)
        self.buffers = K.GaussNewtonRun()
        self.buffers.system = self._sums.view
        self.buffers.transform = _warp.to_warp(self._transform, wp.mat44d)
        self.buffers.state = _warp.to_warp(self._state)

    def _reset(self, transform: np.ndarray) -> None:
        """Start a run at ``transform``: state RUNNING, sums and pair count zero."""
        self._transform[0] = torch.as_tensor(transform, dtype=torch.float64)
        self._state.zero_()
        self._sums.zero_()

    def evaluate(self, launch_system: Callable[[], None], transform: np.ndarray) -> System:
        """One system launch at ``transform``, no step: its :class:`System` (copies)."""
        self._reset(transform)
        with _warp.scoped(self._state):  # on CUDA: torch's stream, ordered after the fills above
            launch_system()
        return self._sums.read()

    def run(self, launch_system: Callable[[], None], init: np.ndarray, max_iterations: int,
            tolerance: float) -> GaussNewtonResult:
        """Iterate ``launch_system()`` (one system launch on these buffers) and the step kernel from ``init``
        until convergence, degeneracy or ``max_iterations`` (< 2³¹: the step kernel takes an int32)."""
        _frame.check_iterations("max_iterations", max_iterations)
        self._reset(init)
        rule = K.StopRule()
        rule.min_pairs, rule.rank_tol = MIN_PAIRS, wp.float64(RANK_TOL)
        rule.tolerance, rule.max_iterations = wp.float64(tolerance), int(max_iterations)
        with _warp.scoped(self._state) as device:
            step = wp.launch(K.gauss_newton_step, 1, device=device, record_cmd=True, inputs=[self.buffers, rule])
            for it in range(1, max_iterations + 1):  # two launches per iteration (the step re-zeroes the sums)
                launch_system()
                step.launch()
                if it % self.check_every == 0 and int(self._state[1]) != int(K.RUNNING):
                    break
        iterations, status, pairs = self._state.tolist()
        return GaussNewtonResult(self._transform[0].cpu().numpy().copy(), iterations, status == int(K.CONVERGED),
                                 status == int(K.DEGENERATE), pairs)
