"""One Gauss-Newton step of a 6-DoF registration, on the device: solve, update the transform, test convergence.

A run's buffers travel as one :class:`GaussNewtonRun` (the :class:`~.normal_equations.NormalEquations` a system
kernel reduces into, the transform and the state). The normal equations stay where a system kernel reduced them;
one thread checks the rank (a shifted Cholesky factor where it proves full rank, else cyclic Jacobi eigenvalues of
the 6×6 matrix), solves by Cholesky in float64 and
left-multiplies ``exp(ξ)`` onto the transform, and clears ``active[0]`` when the run stops: the condition of a
captured loop (``wp.capture_while``), so the iterations need no host read. A system kernel returns at once when the
run has stopped (:func:`running`); the step folds the system's partial rows on CUDA (a block of threads, one
row each) and zeroes the sums after reading them, so an iteration is the system launch and the step.

``state`` (int32): ``[iterations, status, pairs of the last system]``; status RUNNING, CONVERGED (``‖ξ‖ <
tolerance``), DEGENERATE (too few pairs or ``λ_min ≤ rank_tol·λ_max``: the transform is left as it was) or
EXHAUSTED (``max_iterations`` reached).
"""

import warp as wp

from .linalg import se3_exp
from .normal_equations import NormalEquations, block_sums, clear

BLOCK_DIM = 32  # the module's block: the step folds the partial rows in one warp, 4 rows a lane (on the H100 a step
# took 13.6 µs so against 16.2 µs in a block of 256 and 14.7 in one of 128, a row a thread: bench/gpu/profile_icp.py).
# Every launch of the module names it (wp.launch's own default is 256, a second compiled variant)
wp.set_module_options({"enable_backward": False, "block_dim": BLOCK_DIM})

RUNNING = wp.constant(0)
CONVERGED = wp.constant(1)
DEGENERATE = wp.constant(2)
EXHAUSTED = wp.constant(3)
JACOBI_SWEEPS = wp.constant(16)


@wp.struct
class GaussNewtonRun:
    """A run's device buffers: the system's sums, ``transform[0]`` (the estimate), ``state`` (see above) and
    ``active[0]`` (1 while RUNNING, then 0)."""

    system: NormalEquations
    transform: wp.array(dtype=wp.mat44d)
    state: wp.array(dtype=wp.int32)
    active: wp.array(dtype=wp.int32)


@wp.struct
class StopRule:
    """When a run stops: fewer than ``min_pairs`` pairs or ``λ_min ≤ rank_tol·λ_max`` (DEGENERATE), ``‖ξ‖ <
    tolerance`` (CONVERGED), ``max_iterations`` steps (EXHAUSTED)."""

    min_pairs: int
    rank_tol: wp.float64
    tolerance: wp.float64
    max_iterations: int


@wp.func
def running(run: GaussNewtonRun) -> bool:
    """Whether the run still iterates (system kernels return at once otherwise)."""
    return run.state[1] == RUNNING


@wp.func
def eigenvalue_range(A: wp.spatial_matrixd):
    """``(λ_min, λ_max)`` of the symmetric 6×6 ``A`` by cyclic Jacobi rotations."""
    zero = wp.float64(0.0)
    for _sweep in range(JACOBI_SWEEPS):
        off = zero
        diag = zero
        for p in range(6):
            diag += A[p, p] * A[p, p]
            for q in range(p + 1, 6):
                off += A[p, q] * A[p, q]
        if off <= wp.float64(1.0e-30) * diag:
            break
        for p in range(5):
            for q in range(p + 1, 6):
                apq = A[p, q]
                if apq != zero:
                    theta = (A[q, q] - A[p, p]) / (wp.float64(2.0) * apq)
                    t = wp.float64(1.0) / (wp.abs(theta) + wp.sqrt(theta * theta + wp.float64(1.0)))
                    if theta < zero:
                        t = -t
                    c = wp.float64(1.0) / wp.sqrt(t * t + wp.float64(1.0))
                    s = t * c
                    for k in range(6):
                        akp = A[k, p]
                        akq = A[k, q]
                        A[k, p] = c * akp - s * akq
                        A[k, q] = s * akp + c * akq
                    for k in range(6):
                        apk = A[p, k]
                        aqk = A[q, k]
                        A[p, k] = c * apk - s * aqk
                        A[q, k] = s * apk + c * aqk
    lo = A[0, 0]
    hi = A[0, 0]
    for p in range(1, 6):
        lo = wp.min(lo, A[p, p])
        hi = wp.max(hi, A[p, p])
    return lo, hi


@wp.func
def cholesky_factor(A: wp.spatial_matrixd, shift: wp.float64):
    """``(L, ok)``: the Cholesky factor of the symmetric ``A − shift·I`` in the lower triangle of ``L`` (the upper
    one is ``A``'s), and whether every pivot was positive (a failed pivot's ``sqrt`` is NaN)."""
    ok = bool(True)
    for j in range(6):
        d = A[j, j] - shift
        for k in range(j):
            d -= A[j, k] * A[j, k]
        if not d > wp.float64(0.0):
            ok = False
        d = wp.sqrt(d)
        A[j, j] = d
        for i in range(j + 1, 6):
            v = A[i, j]
            for k in range(j):
                v -= A[i, k] * A[j, k]
            A[i, j] = v / d
    return A, ok


@wp.func
def rank_shift(A: wp.spatial_matrixd, rank_tol: wp.float64) -> wp.float64:
    """``2·rank_tol·tr(A)``: a Cholesky factor of ``A`` less this shift proves ``A`` full rank (:func:`degenerate`)."""
    trace = wp.float64(0.0)
    for p in range(6):
        trace += A[p, p]
    return wp.float64(2.0) * rank_tol * trace


@wp.func
def degenerate_unless(A: wp.spatial_matrixd, rank_tol: wp.float64, shift: wp.float64, proven: bool) -> bool:
    """:func:`degenerate` once the factor of ``A − shift·I`` (``shift`` = :func:`rank_shift`) was tried: ``proven``
    says it succeeded with ``shift > 0``, else the Jacobi eigenvalues decide."""
    if shift > wp.float64(0.0) and proven:
        return False
    lo, hi = eigenvalue_range(A)
    return not hi > wp.float64(0.0) or lo <= rank_tol * hi


@wp.func
def degenerate(A: wp.spatial_matrixd, rank_tol: wp.float64) -> bool:
    """``λ_min ≤ rank_tol·λ_max`` (or no positive eigenvalue) for the symmetric positive semi-definite ``A``.

    A factor of ``A − 2·rank_tol·tr(A)·I`` proves ``λ_min > 2·rank_tol·tr(A) ≥ 2·rank_tol·λ_max``: full rank, with a
    margin of twice the tolerance that float64 rounding (~1e-16·tr) cannot cross at ``rank_tol ≫ 1e-16``, so the
    answer is the eigenvalues' (a few flops instead of the Jacobi sweeps, which decide the systems it cannot)."""
    shift = rank_shift(A, rank_tol)
    proven = False
    if shift > wp.float64(0.0):
        _, proven = cholesky_factor(A, shift)
    return degenerate_unless(A, rank_tol, shift, proven)


@wp.func
def triangular_solves(L: wp.spatial_matrixd, b: wp.spatial_vectord):
    """``A⁻¹b`` from the lower-triangular Cholesky factor ``L`` of ``A`` (:func:`cholesky_factor`): ``L y = b``, then
    ``Lᵀ x = y``."""
    x = b
    for i in range(6):  # L y = b
        v = x[i]
        for k in range(i):
            v -= L[i, k] * x[k]
        x[i] = v / L[i, i]
    for ii in range(6):  # Lᵀ x = y
        i = 5 - ii
        v = x[i]
        for k in range(i + 1, 6):
            v -= L[k, i] * x[k]
        x[i] = v / L[i, i]
    return x


@wp.func
def cholesky_solve(A: wp.spatial_matrixd, b: wp.spatial_vectord):
    """``A⁻¹b`` for a symmetric positive definite ``A`` (its :func:`cholesky_factor` ``L Lᵀ``)."""
    L, _ = cholesky_factor(A, wp.float64(0.0))
    return triangular_solves(L, b)


@wp.func
def take_sums(run: GaussNewtonRun) -> int:
    """Count the step and note the system's pairs in the state, and zero the sums for the next system launch (their
    values already read); returns the pairs."""
    state = run.state
    state[0] = state[0] + 1
    n = run.system.pairs[0]
    state[2] = n
    clear(run.system, 0)
    return n


@wp.func
def apply_step(run: GaussNewtonRun, rule: StopRule, xi: wp.spatial_vectord):
    """``T ← exp(ξ)·T`` and the run's status after the step (CONVERGED, EXHAUSTED or still RUNNING)."""
    R, t = se3_exp(wp.vec3d(xi[0], xi[1], xi[2]), wp.vec3d(xi[3], xi[4], xi[5]))
    zero = wp.float64(0.0)
    step = wp.mat44d(
        R[0, 0], R[0, 1], R[0, 2], t[0],
        R[1, 0], R[1, 1], R[1, 2], t[1],
        R[2, 0], R[2, 1], R[2, 2], t[2],
        zero, zero, zero, wp.float64(1.0),
    )  # fmt: skip
    run.transform[0] = step * run.transform[0]
    if wp.length(xi) < rule.tolerance:
        run.state[1] = CONVERGED
    elif run.state[0] >= rule.max_iterations:
        run.state[1] = EXHAUSTED


@wp.func
def step_run(run: GaussNewtonRun, rule: StopRule):
    """``ξ = −H⁻¹g``, ``T ← exp(ξ)·T``, and the run's status (see the module docstring), in one thread; the sums are
    zeroed for the next system launch."""
    if not running(run):
        return
    A = run.system.H[0]
    b = run.system.g[0]
    n = take_sums(run)
    if n < rule.min_pairs or degenerate(A, rule.rank_tol):
        run.state[1] = DEGENERATE
        return
    apply_step(run, rule, cholesky_solve(A, -b))


@wp.func
def fold_rows(system: NormalEquations, lane: int):
    """Add ``system``'s partial rows into row 0 and zero them, one row a thread of the block (rows ``lane + 1,
    lane + 1 + block_dim, …``), summed over the block with tiles (a block of one thread where there are none);
    returns row 0's new ``JᵀWJ`` and ``JᵀWr`` to every thread."""
    H0 = system.H[0]  # read by every thread before the block's sums (a barrier) and thread 0's write
    g0 = system.g[0]
    H_sum, g_sum, chi2_sum, pairs_sum = block_sums(system, 1, lane)
    if lane == 0:
        system.H[0] = H0 + H_sum
        system.g[0] = g0 + g_sum
        system.chi2[0] = system.chi2[0] + chi2_sum
        system.pairs[0] = system.pairs[0] + pairs_sum
    return H0 + H_sum, g0 + g_sum


@wp.func
def factor_in_lanes(A: wp.spatial_matrixd, shift: wp.float64, lane: int):
    """The two Cholesky factors a step needs, side by side in lanes 0 and 1 of the block (one after the other in a
    block of one thread): ``A``'s own factor (lane 0's) and whether ``A − shift·I`` factors (every lane told)."""
    L = A
    ok = int(0)
    for f in range(lane, 2, wp.block_dim()):
        factor, success = cholesky_factor(A, wp.where(f == 0, wp.float64(0.0), shift))
        if f == 0:
            L = factor
        elif success:
            ok = 1
    return L, wp.tile_max(wp.tile(ok))[0] == 1


@wp.kernel
def gauss_newton_step(run: GaussNewtonRun, rule: StopRule):
    """One block (a tiled launch of one block): the system's partial rows folded into row 0 (:func:`fold_rows`),
    ``A``'s factor and the rank proof's in two lanes at once (:func:`factor_in_lanes`), then, in thread 0, the rest of
    :func:`step_run` (the same step) and ``active`` (the condition of a captured loop) cleared once it stops."""
    _, lane = wp.tid()
    if running(run):  # the same in every thread: they read it before thread 0 steps
        A, b = fold_rows(run.system, lane)
        shift = rank_shift(A, rule.rank_tol)
        L, proven = factor_in_lanes(A, shift, lane)
        if lane == 0:
            n = take_sums(run)
            if n < rule.min_pairs or degenerate_unless(A, rule.rank_tol, shift, proven):
                run.state[1] = DEGENERATE
            else:
                apply_step(run, rule, triangular_solves(L, -b))
    if lane == 0:
        run.active[0] = wp.where(running(run), 1, 0)


@wp.kernel
def fold_pairs(system: NormalEquations):
    """One block (a tiled launch): the partial rows' pair counts added into row 0 and zeroed, a row a lane at a time;
    their sums stay (the support's count is all a run reads of its system, and a run's start zeroes every row)."""
    _, lane = wp.tid()
    pairs = int(0)
    for r in range(lane + 1, system.pairs.shape[0], wp.block_dim()):
        pairs += system.pairs[r]
        system.pairs[r] = 0
    total = wp.tile_sum(wp.tile(pairs))
    if lane == 0:
        system.pairs[0] = system.pairs[0] + total[0]


@wp.kernel
def start(run: GaussNewtonRun, support: GaussNewtonRun):
    """Thread ``r`` zeroes row ``r`` of the run's and the support's sums; thread 0 also their states (RUNNING, no
    steps) and sets ``active``: a run starts (the host writes its transform)."""
    r = wp.tid()
    if r < run.system.H.shape[0]:
        clear(run.system, r)
    if r < support.system.H.shape[0]:
        clear(support.system, r)
    if r == 0:
        for i in range(3):
            run.state[i] = 0
            support.state[i] = 0
        run.active[0] = 1


@wp.kernel
def read_out(run: GaussNewtonRun, support: GaussNewtonRun, extra: wp.array(dtype=wp.int32),
             out: wp.array(dtype=wp.float64)):
    """One thread: what the host reads after a run, in one array it copies at once: the state, the transform (row
    major), the support's pairs (row 0: folded), then ``extra`` (the caller's values)."""
    for i in range(3):
        out[i] = wp.float64(run.state[i])
    T = run.transform[0]
    for i in range(4):
        for j in range(4):
            out[3 + 4 * i + j] = T[i, j]
    out[19] = wp.float64(support.system.pairs[0])
    for i in range(extra.shape[0]):
        out[20 + i] = wp.float64(extra[i])
