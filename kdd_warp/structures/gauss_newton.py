"""Gauss-Newton with the solve and the update on the device (``kernels/gauss_newton.py``).

:class:`DeviceGaussNewton` owns the buffers a run needs (normal-equation sums, pair count, transform, state),
allocated once and reused run after run. A system kernel reads the transform and the state from them and
writes the sums; the step kernel folds them (on CUDA), solves, updates and decides whether to go on. A run with a
``key`` (the odometry's, sweep after sweep) is one captured graph (``wp.capture_while`` on the step's ``active``
flag, on the CPU as on CUDA), so it costs one graph launch and one read of its result (a single device
synchronisation), replayed while the key says it reads the same buffers; a one-off run (``icp()``) launches as it
goes, reading the flag every few iterations. Same iterates as the host loop ``T ← exp(−H⁻¹g)·T``
(``tests/test_voxel_map.py`` keeps one as the reference) up to float64 rounding.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable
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
CUDA_THREADS = 16384  # a system kernel's threads on CUDA at most (each reduces a strided subset of the pairs)
CUDA_PARTIAL_ROWS = 64  # the rows they add into on CUDA (256 atomics per address at most): a step folds 2 a lane
# (128 rows took 2.2 µs more a step on the H100, 32 as long as 64: bench/gpu/profile_icp.py); fold_partials 4 a thread
ROWS_PER_FOLD = 4
SYSTEM_BLOCK_DIM = 256  # threads per block of a system launch on CUDA (a sweep's ~10 k threads: 40 blocks)
STEPS_PER_TEST = 4  # iterations a captured loop body holds: the loop tests its flag (a node of its own) once a body;
# the launches of a stopped run return at once
EAGER_STEPS = 8  # iterations a one-off run launches between reads of its loop's flag (a multiple of STEPS_PER_TEST)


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
    """Zeroed float64 sums ``JᵀWJ, JᵀWr, χ²`` and the int32 pair count on ``device``, row 0 and, on CUDA,
    ``CUDA_PARTIAL_ROWS`` partial rows that :meth:`fold` adds into it; ``view`` is the kernels'
    :class:`~kdd_warp.kernels.normal_equations.NormalEquations` over them (zero-copy)."""

    def __init__(self, device: torch.device):
        device = torch.device(device)
        rows = 1 + (CUDA_PARTIAL_ROWS if device.type == "cuda" else 0)
        self._H = torch.zeros((rows, 6, 6), dtype=torch.float64, device=device)
        self._g = torch.zeros((rows, 6), dtype=torch.float64, device=device)
        self._chi2 = torch.zeros(rows, dtype=torch.float64, device=device)
        self._pairs = torch.zeros(rows, dtype=torch.int32, device=device)
        self.view = normal_equations.NormalEquations()
        self.view.H = _warp.to_warp(self._H, wp.spatial_matrixd)
        self.view.g = _warp.to_warp(self._g, wp.spatial_vectord)
        self.view.chi2, self.view.pairs = _warp.to_warp(self._chi2), _warp.to_warp(self._pairs)
        self._fold = self._fold_pairs = None
        if rows > 1:
            with _warp.scoped(self._H) as wdevice:
                self._fold = wp.launch(normal_equations.fold_partials, math.ceil((rows - 1) / ROWS_PER_FOLD),
                                       device=wdevice, record_cmd=True, inputs=[self.view, ROWS_PER_FOLD])
                self._fold_pairs = wp.launch_tiled(K.fold_pairs, dim=[1], device=wdevice, record_cmd=True,
                                                   inputs=[self.view], block_dim=K.BLOCK_DIM)

    def fold(self) -> None:
        """Add the partial rows into row 0 (nothing on the CPU, which has none); inside a Warp device scope."""
        if self._fold is not None:
            self._fold.launch()

    def fold_pairs(self) -> None:
        """:meth:`fold` of the pair count alone (the partial sums stay until the next run's start zeroes them)."""
        if self._fold_pairs is not None:
            self._fold_pairs.launch()

    @property
    def pairs(self) -> torch.Tensor:
        """The pair count (row 0, 0-d int32; folded only after :meth:`fold`)."""
        return self._pairs[0]

    def totals(self) -> NormalEquations:
        """The sums (folded) as fresh device tensors, with no host read."""
        with _warp.scoped(self._H):
            self.fold()
        return NormalEquations(self._H[0].clone(), self._g[0].clone(), self._chi2[0].clone())

    def read(self) -> System:
        """The sums (folded) as fresh tensors, and the pair count (a host read)."""
        return System(*self.totals(), int(self._pairs[0].item()))


@dataclass
class GaussNewtonResult:
    """A run's end: its transform, steps, how it stopped, its pairs at the last system launch and, when the run
    counted it (``support``), the pairs at the end transform by the support rule (else 0); ``also_read`` the values
    of the caller's tensor read with it (None when none was given)."""

    transform: np.ndarray
    iterations: int
    converged: bool
    degenerate: bool
    pairs: int
    support: int = 0
    also_read: list | None = None


class PendingRun(NamedTuple):
    """A launched run whose result the host has not read: ``readback`` (:func:`K.read_out`'s values, copy
    queued) and whether the caller's ``also_read`` values follow them."""

    readback: _warp.Readback
    also_read: bool

    def result(self) -> GaussNewtonResult:
        """The run's :class:`GaussNewtonResult`, once its copy is done (a wait)."""
        out = self.readback.values()
        iterations, status, pairs = (int(v) for v in out[:3])
        return GaussNewtonResult(out[3:19].reshape(4, 4), iterations, status == int(K.CONVERGED),
                                 status == int(K.DEGENERATE), pairs, int(out[19]),
                                 out[20:].astype(np.int64).tolist() if self.also_read else None)


class DeviceGaussNewton:
    """Buffers and driver of device-side Gauss-Newton runs on ``device``. ``buffers`` is the
    :class:`~kdd_warp.kernels.gauss_newton.GaussNewtonRun` a system kernel takes (its sums are zero when it runs);
    ``support_buffers`` the run a support launch takes after the loop: its own sums and state, the run's transform."""

    def __init__(self, device: torch.device | str):
        self.device = torch.device(device)
        self._sums = SystemSums(self.device)
        self._transform = _warp.Staged((1, 4, 4), torch.float64, self.device)
        self._state = torch.zeros(3, dtype=torch.int32, device=self.device)
        self._active_flag = _warp.Readback((1,), torch.int32, self.device)  # read by one-off runs
        self._active = self._active_flag.tensor
        self.buffers = K.GaussNewtonRun()
        self.buffers.system = self._sums.view
        self.buffers.transform = _warp.to_warp(self._transform.tensor, wp.mat44d)
        self.buffers.state = _warp.to_warp(self._state)
        self.buffers.active = _warp.to_warp(self._active)
        self._support = SystemSums(self.device)
        self._support_state = torch.zeros(3, dtype=torch.int32, device=self.device)
        support = self.support_buffers = K.GaussNewtonRun()
        support.system, support.transform = self._support.view, self.buffers.transform
        support.state, support.active = _warp.to_warp(self._support_state), self.buffers.active
        with _warp.scoped(self._state) as device:  # state RUNNING, sums zero: one launch, in a run's graph too
            self._start = wp.launch(K.start, self._sums.view.H.shape[0], device=device, record_cmd=True,
                                    inputs=[self.buffers, self.support_buffers], block_dim=K.BLOCK_DIM)
        self._graph: wp.Graph | None = None
        self._graph_key: Hashable | None = None
        self._result: _warp.Readback | None = None  # what the graph's run leaves for the host (K.read_out)

    def evaluate(self, launch_system: Callable[[], None], transform: np.ndarray) -> System:
        """One system launch at ``transform``, no step: its :class:`System` (copies)."""
        self._transform.write(np.asarray(transform, dtype=np.float64)[None])
        with _warp.scoped(self._state):  # on CUDA: torch's stream, ordered after the transform's copy
            self._start.launch()
            launch_system()
        return self._sums.read()

    def run(self, launch_system: Callable[[], None], init: np.ndarray, max_iterations: int, tolerance: float,
            key: Hashable | None = None, support: Callable[[], None] | None = None,
            also_read: torch.Tensor | None = None) -> GaussNewtonResult:
        """Iterate ``launch_system()`` (one system launch on these buffers) and the step kernel from ``init``
        until convergence, degeneracy or ``max_iterations`` (< 2³¹: the step kernel takes an int32), then launch
        ``support()`` (a system launch on ``support_buffers``) once if given. ``key``: equal to the last run's when
        the launches read the same buffers (whose contents may change): the run is a captured graph, replayed while
        the key stays, and one read; None: a one-off run, launched as it goes (a graph's instantiation costs
        milliseconds on CUDA), reading the loop's flag every ``EAGER_STEPS`` iterations. ``also_read``: a small int32
        device tensor of the caller's (e.g. the map's claimed slots) read with the result, after the run. Either
        way the same launches in the same order: the same answers."""
        return self.launch(launch_system, init, max_iterations, tolerance, key, support, also_read).result()

    def launch(self, launch_system: Callable[[], None], init: np.ndarray, max_iterations: int, tolerance: float,
               key: Hashable | None = None, support: Callable[[], None] | None = None,
               also_read: torch.Tensor | None = None) -> PendingRun:
        """:meth:`run`, its result read later: the run and the copy of its result are queued (a graph run waits for
        nothing), :meth:`PendingRun.result` waits for that copy. The buffers hold this run's until the next."""
        _frame.check_iterations("max_iterations", max_iterations)
        extra = None if also_read is None else (also_read.data_ptr(), also_read.numel())
        graph_key = None if key is None else (key, int(max_iterations), float(tolerance), support is not None, extra)
        self._transform.write(np.asarray(init, dtype=np.float64)[None])
        with _warp.scoped(self._state) as device:
            if graph_key is None:
                iteration, finish, result = self._launches(device, launch_system, int(max_iterations),
                                                           float(tolerance), support, also_read)
                self._start.launch()
                for _ in range(0, max_iterations, EAGER_STEPS):
                    for _ in range(EAGER_STEPS // STEPS_PER_TEST):
                        iteration()
                    if not self._active_flag.read()[0]:
                        break
                finish()
            else:
                if graph_key != self._graph_key:
                    self._graph_key = None
                    iteration, finish, self._result = self._launches(device, launch_system, int(max_iterations),
                                                                     float(tolerance), support, also_read)
                    self._graph = self._capture(device, iteration, finish)
                    self._graph_key = graph_key
                wp.capture_launch(self._graph)
                result = self._result
            result.queue()
        return PendingRun(result, also_read is not None)

    def _launches(self, device: str, launch_system: Callable[[], None], max_iterations: int, tolerance: float,
                  support: Callable[[], None] | None,
                  also_read: torch.Tensor | None) -> tuple[Callable[[], None], Callable[[], None], _warp.Readback]:
        """A run's launches on Warp ``device`` after its start: ``STEPS_PER_TEST`` iterations (``launch_system()``
        and the step), and its end: ``support()`` and the values the host reads (with those of ``also_read``, int32)
        into the returned buffer."""
        rule = K.StopRule()
        rule.min_pairs, rule.rank_tol = MIN_PAIRS, wp.float64(RANK_TOL)
        rule.tolerance, rule.max_iterations = wp.float64(tolerance), max_iterations
        step = wp.launch_tiled(K.gauss_newton_step, dim=[1], device=device, record_cmd=True,
                               inputs=[self.buffers, rule], block_dim=K.BLOCK_DIM)  # one warp folds the rows

        extra = torch.zeros(0, dtype=torch.int32, device=self.device) if also_read is None else also_read
        result = _warp.Readback((20 + extra.numel(),), torch.float64, self.device)
        read_out = wp.launch(K.read_out, 1, device=device, record_cmd=True, block_dim=K.BLOCK_DIM,
                             inputs=[self.buffers, self.support_buffers, _warp.to_warp(extra.reshape(-1)),
                                     _warp.to_warp(result.tensor)])

        def iteration() -> None:
            for _ in range(STEPS_PER_TEST):
                launch_system()
                step.launch()

        def finish() -> None:
            if support is not None:
                support()
                self._support.fold_pairs()  # its pair count is all the host reads of it
            read_out.launch()

        return iteration, finish, result

    def _capture(self, device: str, iteration: Callable[[], None], finish: Callable[[], None]) -> wp.Graph:
        """The run's start, the loop ``while active: iteration()``, then ``finish()``, as a graph on Warp
        ``device``."""

        def body() -> None:
            self._start.launch()
            wp.capture_while(self.buffers.active, iteration)
            finish()

        return _warp.capture(device, body)
