"""Robust Gauss-Newton ICP: the normal equations in one Warp kernel, and nearest-neighbour ICP on top.

Residuals are ``r = T·p − q``; twists are ``(ρ translation, φ rotation)`` and updates left-multiply,
``T ← exp(ξ)·T``. Pairs are weighted by Geman-McClure, ``w = κ² / (κ + e²)²`` with ``e²`` the squared
residual (m²), so the kernel scale ``κ`` is a squared distance (m²): a pair's weight is 1/4 at ``e² = κ``
(``kernels/normal_equations.py``).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import torch
import warp as wp

from .. import _frame, _warp
from .._checks import check_points, check_positive, check_same_device, check_transform, check_values
from ..kernels import icp as K
from ..result import RegistrationResult
from ..structures import gauss_newton
from ..structures.gauss_newton import DeviceGaussNewton, NormalEquations, SystemSums, system_threads
from ..structures.nearest import NearestCache, NearestIndex


class NearestSystem(NamedTuple):
    """:func:`nearest_system`'s parts: the target's index, the sources' cache and the recorded system launch."""

    index: NearestIndex
    cache: NearestCache
    launch: Callable[[], None]


def _normals(normals: torch.Tensor | None, device: torch.device) -> wp.array:
    """The kernels' view of float64 contiguous ``normals``; ``None``: an empty array (all point-to-point)."""
    return _warp.to_warp(torch.empty((0, 3), dtype=torch.float64, device=device) if normals is None else normals,
                         wp.vec3d)


class _Workspace:
    """A thread's zeroed sums and non-finite flags for :func:`normal_equations` on one device (each call leaves them
    zeroed: ``take_sums`` folds and clears them), with their kernel views."""

    def __init__(self, device: torch.device):
        self.sums = SystemSums(device)
        self.bad = torch.zeros(3, dtype=torch.int32, device=device)
        self.bad_view = _warp.to_warp(self.bad)


_workspaces = threading.local()


def _workspace(device: torch.device) -> _Workspace:
    """This thread's :class:`_Workspace` for ``device``: a call's last use of it is done when the call returns (its
    read waits for it, whatever the stream), so only calls from other threads could overlap it."""
    known = getattr(_workspaces, "by_device", None)
    if known is None:
        known = _workspaces.by_device = {}
    if device not in known:
        known[device] = _Workspace(device)
    return known[device]


def normal_equations(src: torch.Tensor, tgt: torch.Tensor, normals: torch.Tensor | None, transform: np.ndarray,
                     kernel_scale: float) -> tuple[NormalEquations, list[str]]:
    """Unchecked core of :func:`icp_normal_equations` (contiguous ``[N, 3]`` inputs of one float dtype): the system,
    and the names of the inputs holding NaN or inf (one host read, after the launches; none when ``N = 0``)."""
    n, device = src.shape[0], src.device
    if n == 0:
        out = torch.zeros(43, dtype=torch.float64, device=device)
        return NormalEquations(out[:36].view(6, 6), out[36:42], out[42]), []
    out = torch.empty(46, dtype=torch.float64, device=device)
    space = _workspace(device)
    vec = _warp.vec3_type(src.dtype)
    no_normals = torch.empty((0, 3), dtype=src.dtype, device=device)
    with _warp.scoped(src) as wdevice:
        threads = system_threads(n, wdevice)
        wp.launch(K.OVERLOADS[vec], threads, device=wdevice,
                  inputs=[_warp.to_arg(src, vec), _warp.to_arg(tgt, vec),
                          _warp.to_arg(no_normals if normals is None else normals, vec),
                          wp.mat44d(*transform.ravel().tolist()), wp.float64(kernel_scale), threads,
                          space.sums.view, space.bad_view])
        wp.launch_tiled(K.take_sums, dim=[1], device=wdevice, block_dim=K.FOLD_BLOCK_DIM,
                        inputs=[space.sums.view, space.bad_view, _warp.to_arg(out)])
    flags = out[43:].tolist()  # the one host read
    bad = [name for name, flag in zip(("src_points", "tgt_points", "tgt_normals"), flags, strict=True) if flag]
    return NormalEquations(out[:36].view(6, 6), out[36:42], out[42]), bad


def icp_normal_equations(
    src_points: torch.Tensor,
    tgt_points: torch.Tensor,
    transform,
    kernel_scale: float,
    tgt_normals: torch.Tensor | None = None,
) -> NormalEquations:
    """Gauss-Newton normal equations of paired residuals ``r_i = T·src_i − tgt_i``, Geman-McClure weighted.

    Args:
        src_points, tgt_points: ``[N, 3]`` float32/float64 pairs, one device (``cpu`` or ``cuda``).
        transform: 4×4 rigid ``T`` (numpy or torch), applied to the source points.
        kernel_scale: Geman-McClure ``κ`` (m², > 0): ``w = κ² / (κ + e²)²``.
        tgt_normals: optional ``[N, 3]`` normals: a pair with a non-zero normal is point-to-plane (residual
            ``n̂ᵀr`` with ``n̂`` the normalised normal), one with a zero normal point-to-point.

    Returns:
        :class:`~kdd_warp.structures.gauss_newton.NormalEquations` ``(H = JᵀWJ [6, 6], g = JᵀWr [6], chi2 = Σ w·e²)``,
        float64 tensors on the input device, accumulated in float64; twists are ``(ρ, φ)`` of a left
        perturbation, so the step is ``ξ = −H⁻¹g``.
    """
    check_points("src_points", src_points, finite=False)
    check_points("tgt_points", tgt_points, finite=False)
    if tgt_normals is not None:
        check_points("tgt_normals", tgt_normals, finite=False)
    check_same_device(src_points=src_points, tgt_points=tgt_points, tgt_normals=tgt_normals)
    if tgt_points.shape[0] != src_points.shape[0]:
        raise ValueError(f"tgt_points has {tgt_points.shape[0]} rows but src_points has {src_points.shape[0]}")
    if tgt_normals is not None:
        if tgt_normals.shape[0] != src_points.shape[0]:
            raise ValueError(f"tgt_normals has {tgt_normals.shape[0]} rows but src_points has {src_points.shape[0]}")
    T = check_transform("transform", transform)
    kernel_scale = check_positive("kernel_scale", kernel_scale)
    inputs = [src_points, tgt_points] + ([] if tgt_normals is None else [tgt_normals])
    dtype = src_points.dtype if all(t.dtype == src_points.dtype for t in inputs) else torch.float64
    src, tgt, normals = (None if t is None else t.to(dtype).contiguous() for t in (src_points, tgt_points, tgt_normals))
    system, bad = normal_equations(src, tgt, normals, T, kernel_scale)  # the values checked in its one host read
    if bad:
        raise ValueError(f"{bad[0]} contains NaN or inf")
    return system


def _nearest(src: torch.Tensor, index: NearestIndex, T: np.ndarray, cache: NearestCache):
    """Source rows with a target within the index radius after ``T``, their nearest targets and the distances."""
    Tt = _warp.to_device(T, torch.float64, src.device)
    idx, d2 = index.query(src @ Tt[:3, :3].T + Tt[:3, 3], cache)
    rows = torch.nonzero(idx >= 0, as_tuple=True)[0]
    return rows, idx[rows], d2[rows]


def nearest_system(src: torch.Tensor, tgt: torch.Tensor, normals: torch.Tensor | None, radius: float,
                   kernel: float, gn: DeviceGaussNewton) -> NearestSystem:
    """Unchecked core of :func:`icp`'s iterations on float64 contiguous clouds: a :class:`NearestIndex` over the
    target (built once), the sources' :class:`NearestCache` and a recorded launch on ``gn``'s buffers that pairs
    each ``T·src`` with its nearest target within ``radius`` and reduces the normal equations, correspondences and
    sums fused (searches that the cache proves unnecessary are skipped)."""
    index = NearestIndex(tgt, radius)
    cache = index.cache(src.shape[0], src.device)
    with _warp.scoped(src) as wdevice:
        threads = system_threads(src.shape[0], wdevice)
        launch = wp.launch(
            K.nearest_normal_equations, threads, device=wdevice, record_cmd=True,
            inputs=[index.view, cache.view, _warp.to_warp(src, wp.vec3d), _warp.to_warp(tgt, wp.vec3d),
                    _normals(normals, src.device), wp.float64(kernel), threads, gn.buffers],
            block_dim=gauss_newton.SYSTEM_BLOCK_DIM)
    return NearestSystem(index, cache, launch.launch)


def icp(
    source: torch.Tensor,
    target: torch.Tensor,
    init=None,
    max_correspondence_distance: float = 1.0,
    kernel_scale: float | None = None,
    max_iterations: int = 500,
    tolerance: float = 1e-4,
    target_normals: torch.Tensor | None = None,
) -> RegistrationResult:
    """Robust ICP of ``source`` onto ``target`` with nearest-neighbour correspondences.

    Args:
        source: ``[M, 3]`` float32/float64; target: ``[N, 3]``, same device (``cpu`` or ``cuda``).
        init: initial 4×4 ``T_target_source`` (default identity).
        max_correspondence_distance: pairs farther apart than this (metres, > 0) after the current estimate
            are dropped; nearest neighbours come from a hash grid over the target, built once per call.
        kernel_scale: Geman-McClure ``κ`` (m², > 0; ``w = κ² / (κ + e²)²``); default the number
            ``max_correspondence_distance / 9`` (KISS-ICP 0.x's rule: with the distance τ = 3σ, κ = σ/3).
        max_iterations: Gauss-Newton iterations at most (> 0); tolerance: stop when ``‖ξ‖`` falls below it.
        target_normals: optional ``[N, 3]``: point-to-plane where a target normal is non-zero.

    The iterations run in a local frame at the target's bounding-box centre (float64 subtraction before any
    float32 search), so the estimate, the rank test and the convergence test do not depend on where the origin
    is; coordinates beyond ±1e9 m, a larger ``max_correspondence_distance`` or init translation, and
    ``max_iterations ≥ 2³¹`` raise ``ValueError``.

    Returns:
        :class:`~kdd_warp.result.RegistrationResult` with the 4×4 float64 transformation, the final inlier pairs
        (within ``max_correspondence_distance``), fitness = inliers / M, inlier RMSE, and ``converged``; a
        degenerate problem (too few pairs, rank-deficient system such as one plane in point-to-plane) or an
        empty cloud gives ``converged=False`` with the last finite estimate. ``info`` holds ``iterations`` and
        ``degenerate``.
    """
    check_points("source", source, finite=False)  # the bounds read below checks them
    check_points("target", target, finite=False)
    if target_normals is not None:
        check_points("target_normals", target_normals)
    check_same_device(source=source, target=target, target_normals=target_normals)
    if target_normals is not None:
        if target_normals.shape[0] != target.shape[0]:
            raise ValueError(f"target_normals has {target_normals.shape[0]} rows but target has {target.shape[0]}")
    T0 = np.eye(4) if init is None else check_transform("init", init)
    _frame.check_scalar_limit("init's translation", float(np.abs(T0[:3, 3]).max()), _frame.COORDINATE_LIMIT)
    radius = check_positive("max_correspondence_distance", max_correspondence_distance)
    _frame.check_scalar_limit("max_correspondence_distance", radius, _frame.COORDINATE_LIMIT)
    kernel = radius / 9.0 if kernel_scale is None else check_positive("kernel_scale", kernel_scale)
    max_iterations = _frame.check_iterations(
        "max_iterations", check_positive("max_iterations", max_iterations, integer=True))
    tolerance = check_positive("tolerance", tolerance)
    if source.shape[0] == 0 or target.shape[0] == 0:
        check_values({"source": source, "target": target})  # no bounds to read
        return RegistrationResult(transformation=T0, info={"iterations": 0, "degenerate": True})
    start = time.perf_counter()
    origin = _frame.centre(*_frame.many_bounds([source, target], ["source", "target"])[1])  # the target's centre
    src, tgt = _frame.local(source, origin, torch.float64), _frame.local(target, origin, torch.float64)
    nrm = None if target_normals is None else target_normals.double().contiguous()
    solver = DeviceGaussNewton(src.device)
    index, cache, system = nearest_system(src, tgt, nrm, radius, kernel, solver)
    gn = solver.run(system, _frame.to_local(T0, origin), max_iterations, tolerance)
    rows, cols, d2 = _nearest(src, index, gn.transform, cache)
    n_in = rows.numel()
    pairs, rmse = _warp.to_host(torch.stack([rows, cols], 1), d2.double().mean().sqrt().reshape(1) if n_in
                                else torch.zeros(1, dtype=torch.float64, device=src.device))  # one read for both
    return RegistrationResult(
        transformation=_frame.to_world(gn.transform, origin),
        inliers=pairs.numpy(),
        fitness=n_in / source.shape[0],
        inlier_rmse=float(rmse[0]),
        converged=gn.converged,
        timings={"icp": time.perf_counter() - start},
        info={"iterations": gn.iterations, "degenerate": gn.degenerate},
    )
