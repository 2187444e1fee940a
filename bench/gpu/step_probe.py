"""Probe kernels for ``profile_icp.py``: where a Gauss-Newton step's time goes on CUDA (compiled on the card's host).

``step_one_thread`` is the step without the tiled fold (the sums folded by ``fold_partials`` before it), so the
difference to ``fold_partials`` alone is the serial solve; ``nothing`` is the floor of a graph node.
"""

import warp as wp
from kdd_warp.kernels.gauss_newton import GaussNewtonRun, StopRule, running, step_run

wp.set_module_options({"enable_backward": False, "block_dim": 32})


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


@wp.kernel
def zero_rows(H: wp.array2d(dtype=wp.float64), g: wp.array2d(dtype=wp.float64), chi2: wp.array(dtype=wp.float64),
              pairs: wp.array(dtype=wp.int32)):
    """A system's rows zeroed a thread an element (``H`` as ``[rows, 36]``, ``g`` as ``[rows, 6]``): coalesced."""
    r, c = wp.tid()
    H[r, c] = wp.float64(0.0)
    if c < 6:
        g[r, c] = wp.float64(0.0)
    if c == 0:
        chi2[r] = wp.float64(0.0)
        pairs[r] = 0


@wp.kernel
def fold_columns(H: wp.array2d(dtype=wp.float64), g: wp.array2d(dtype=wp.float64), chi2: wp.array(dtype=wp.float64),
                 pairs: wp.array(dtype=wp.int32)):
    """The partial rows folded into row 0 a thread a column (44 threads: 36 of ``H``, 6 of ``g``, ``chi2``,
    ``pairs``), each zeroed after reading: no atomics, loads coalesced across the threads."""
    c = wp.tid()
    rows = H.shape[0]
    if c < 36:
        s = wp.float64(0.0)
        for r in range(1, rows):
            s += H[r, c]
            H[r, c] = wp.float64(0.0)
        H[0, c] = H[0, c] + s
    elif c < 42:
        s = wp.float64(0.0)
        for r in range(1, rows):
            s += g[r, c - 36]
            g[r, c - 36] = wp.float64(0.0)
        g[0, c - 36] = g[0, c - 36] + s
    elif c == 42:
        s = wp.float64(0.0)
        for r in range(1, rows):
            s += chi2[r]
            chi2[r] = wp.float64(0.0)
        chi2[0] = chi2[0] + s
    else:
        n = int(0)  # noqa: UP018 (a dynamic Warp variable, mutated in the loop)
        for r in range(1, rows):
            n += pairs[r]
            pairs[r] = 0
        pairs[0] = pairs[0] + n

