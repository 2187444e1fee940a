"""Probe kernels for ``profile_icp.py``: where a Gauss-Newton step's time goes on CUDA (compiled on the card's host).

``step_one_thread`` is the step without the tiled fold (the sums folded by ``fold_partials`` before it), so the
difference to ``fold_partials`` alone is the serial solve; ``nothing`` is the floor of a graph node.
"""

import warp as wp
from kdd_warp.kernels.gauss_newton import GaussNewtonRun, StopRule, running, step_run

wp.set_module_options({"enable_backward": False})


@wp.kernel
def step_one_thread(run: GaussNewtonRun, rule: StopRule):
    """The step's solve, update and test in one thread, with the sums already folded into row 0."""
    step_run(run, rule)
    run.active[0] = wp.where(running(run), 1, 0)


@wp.kernel
def nothing(run: GaussNewtonRun):
    """A graph node that does no work."""
    if run.state[0] < 0:
        run.active[0] = 0
