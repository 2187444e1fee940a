"""Gauss-Newton runs of many drives solved together on the device (``kernels/batch_odometry.py``).

:class:`BatchGaussNewton` holds one row per drive of what :class:`~.gauss_newton.DeviceGaussNewton` holds for one
(sums, pair count, transform, state, and the support count's sums and state), in stacked tensors. A run of some
drives is one captured graph, as the single run's: the starts, then ``while any drive runs: one system launch and
one step launch for all``, then the support launch; one host read at the end. A drive's iterates are those of its
single run: its step is the single step, and a stopped drive's launches are no-ops, so iterating while any drive
runs changes nothing for the others.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Sequence

import numpy as np
import torch
import warp as wp

from .. import _frame, _warp
from ..kernels import batch_odometry as B
from ..kernels import gauss_newton as K
from ..kernels import normal_equations
from .gauss_newton import MIN_PAIRS, RANK_TOL, GaussNewtonResult

SUMS = 6 * 6 + 6 + 1  # JᵀWJ, JᵀWr, χ² per drive
GRAPHS = 8  # captured runs kept (drive subsets come and go: the bootstrap, a drive without a sweep)


class BatchGaussNewton:
    """Buffers and driver of the Gauss-Newton runs of ``n`` drives on ``device``; a run involves the drives it
    names (``drives``: indices into the ``n``), and the kernels see them in that order (``runs(drives)``, and
    ``support_runs(drives)``: each drive's support sums and state at its run's transform)."""

    def __init__(self, n: int, device: torch.device | str):
        self.device = torch.device(device)
        self._values = torch.zeros((2, n, SUMS), dtype=torch.float64, device=self.device)  # the runs', the supports'
        self._pairs = torch.zeros((2, n), dtype=torch.int32, device=self.device)
        self._states = torch.zeros((2, n, 3), dtype=torch.int32, device=self.device)
        self._transforms = torch.eye(4, dtype=torch.float64, device=self.device).repeat(n, 1, 1)
        self._starts = _warp.Staged((n, 4, 4), torch.float64, self.device)
        self._active = torch.zeros(1, dtype=torch.int32, device=self.device)
        self._views = [[self._run_view(d, support) for d in range(n)] for support in (0, 1)]
        self._arrays: dict[tuple, wp.array] = {}
        self._graphs: dict[Hashable, tuple] = {}  # each graph with what it reads (kept alive while it is kept)

    def _run_view(self, d: int, support: int) -> K.GaussNewtonRun:
        """Drive ``d``'s run (``support`` 0) or support run (1) as the single run's
        :class:`~kdd_warp.kernels.gauss_newton.GaussNewtonRun`."""
        w, values = _warp.to_warp, self._values[support, d]
        system = normal_equations.NormalEquations()
        system.H = w(values[:36].view(1, 6, 6), wp.spatial_matrixd)
        system.g = w(values[36:42].view(1, 6), wp.spatial_vectord)
        system.chi2 = w(values[42:])
        system.pairs = w(self._pairs[support, d:d + 1])
        run = K.GaussNewtonRun()
        run.system, run.transform = system, w(self._transforms[d:d + 1], wp.mat44d)
        run.state, run.active = w(self._states[support, d]), w(self._active)
        return run

    def _runs(self, drives: Sequence[int], support: int) -> wp.array:
        key = (tuple(drives), support)
        if key not in self._arrays:
            if len(self._arrays) >= 64:  # drives come and go: keep the recent subsets only
                self._arrays.clear()
            self._arrays[key] = wp.array([self._views[support][d] for d in key[0]], dtype=K.GaussNewtonRun,
                                         device=_warp.device_name(self.device))
        return self._arrays[key]

    def runs(self, drives: Sequence[int]) -> wp.array:
        """The runs of ``drives``, in that order, as a Warp array (kept for reuse)."""
        return self._runs(drives, 0)

    def support_runs(self, drives: Sequence[int]) -> wp.array:
        """The support runs of ``drives`` (their own sums and state, the runs' transforms), as a Warp array."""
        return self._runs(drives, 1)

    def run(self, launch_system: Callable[[], None], drives: Sequence[int], inits: Sequence[np.ndarray],
            max_iterations: int, tolerance: float, key: Hashable | None = None,
            support: Callable[[], None] | None = None) -> list[GaussNewtonResult]:
        """Iterate ``launch_system()`` (one system launch over the drives' runs) and one step launch from each
        drive's ``init`` while any drive runs, at most ``max_iterations`` (< 2³¹) times, then launch ``support()``
        (a system launch over ``support_runs(drives)``) once if given: one captured graph, one host read. ``key``:
        equal to an earlier run's when the launches read the same buffers (whose contents may change), so that
        run's graph is replayed; None captures anew."""
        _frame.check_iterations("max_iterations", max_iterations)
        m = len(drives)
        starts = np.zeros((self._starts.tensor.shape[0], 4, 4))
        starts[:m] = np.stack(inits)
        self._starts.write(starts)
        graph_key = None if key is None else (key, tuple(drives), int(max_iterations), float(tolerance),
                                              support is not None)
        with _warp.scoped(self._states) as device:
            captured = self._graphs.get(graph_key) if graph_key is not None else None
            if captured is None:
                captured = self._capture(device, launch_system, drives, int(max_iterations), float(tolerance),
                                         support)
                if graph_key is not None:
                    if len(self._graphs) >= GRAPHS:
                        self._graphs.pop(next(iter(self._graphs)))
                    self._graphs[graph_key] = captured
            wp.capture_launch(captured[0])
        states, transforms, supported = _warp.to_host(self._states[0], self._transforms, self._pairs[1])
        states, transforms, supported = states.tolist(), transforms.numpy(), supported.tolist()
        counted = support is not None
        return [GaussNewtonResult(transforms[d].copy(), *self._summary(states[d]), supported[d] if counted else 0)
                for d in drives]

    @staticmethod
    def _summary(state: list[int]) -> tuple[int, bool, bool, int]:
        iterations, status, pairs = state
        return iterations, status == int(K.CONVERGED), status == int(K.DEGENERATE), pairs

    def _capture(self, device: str, launch_system: Callable[[], None], drives: Sequence[int], max_iterations: int,
                 tolerance: float, support: Callable[[], None] | None) -> tuple:
        """The starts, ``while any runs: launch_system(); steps(); any_running()``, then ``support()``, as a graph
        on Warp ``device``; with the run arrays and the recorded launches it reads, so that the arrays they hold
        (the maps' tables, the inputs) live as long as the graph is kept."""
        rule = K.StopRule()
        rule.min_pairs, rule.rank_tol = MIN_PAIRS, wp.float64(RANK_TOL)
        rule.tolerance, rule.max_iterations = wp.float64(tolerance), max_iterations
        runs = self.runs(drives)
        supports = self.support_runs(drives) if support is not None else runs
        m, launch = len(drives), wp.launch
        active = _warp.to_warp(self._active)
        start = launch(B.start_runs, m, device=device, record_cmd=True,
                       inputs=[runs, supports, _warp.to_warp(self._starts.tensor, wp.mat44d), active])
        step = launch(B.gauss_newton_steps, m, device=device, record_cmd=True, inputs=[runs, rule])
        flag = launch(B.any_running, 1, device=device, record_cmd=True, inputs=[runs, active])

        def iteration() -> None:
            launch_system()
            step.launch()
            flag.launch()

        def body() -> None:
            start.launch()
            wp.capture_while(active, iteration)
            if support is not None:
                support()

        return _warp.capture(device, body), runs, supports, launch_system, support
