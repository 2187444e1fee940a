"""RANSAC rigid registration over putative correspondences, every hypothesis in parallel."""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np
import torch
import warp as wp

from .. import _frame, _warp
from .._checks import (
    INDEX_LIMIT,
    check_int,
    check_memory,
    check_number,
    check_points,
    check_positive,
    check_same_device,
    check_tensor,
    check_values,
)
from ..kernels import ransac as K
from ..result import RegistrationResult

MAX_SAMPLE_SIZE = 64
SEED_LIMIT = 2**31  # seeds are in [0, SEED_LIMIT): wp.rand_init takes an int32


class Hypotheses(NamedTuple):
    """One row per hypothesis: ``samples [H, s]`` int32 correspondence rows, ``rotations [H, 3, 3]`` and
    ``translations [H, 3]`` float64, ``valid [H]`` int32 (0: rejected by the edge or degeneracy check)."""

    samples: torch.Tensor
    rotations: torch.Tensor
    translations: torch.Tensor
    valid: torch.Tensor


class Refit(NamedTuple):
    """``transform [4, 4]`` float64, its ``inliers [C]`` bool mask over the correspondences and their ``count``
    (0-d int32), on the device."""

    transform: torch.Tensor
    inliers: torch.Tensor
    count: torch.Tensor


class RansacFit(NamedTuple):
    """The outcome of :func:`ransac`: ``transform`` 4×4 float64 numpy in the rows' frame (``None`` when nothing
    survived), ``inliers [C]`` bool mask over the correspondences (device), their ``inlier_rmse``, ``info`` (best
    hypothesis, its count, timings) and the inliers' ``count``."""

    transform: np.ndarray | None
    inliers: torch.Tensor
    inlier_rmse: float
    info: dict
    count: int = 0


class MatchFit(NamedTuple):
    """The outcome of :func:`ransac_matches`: ``transform`` 4×4 float64 numpy ``T_target_source`` in the inputs'
    frame (``None`` when fewer than 3 inliers support one), ``inliers [C]`` bool mask over the matches,
    ``inlier_rmse`` (float64), ``info`` and the inliers' ``count`` (read with the rest: no sum to read)."""

    transform: np.ndarray | None
    inliers: torch.Tensor
    inlier_rmse: float
    info: dict
    count: int = 0


def _check_inputs(src_points, tgt_points, correspondences) -> None:
    """Shapes, dtypes and devices, then the values (finite points, indices in range) in one host read."""
    check_points("src_points", src_points, finite=False)
    check_points("tgt_points", tgt_points, finite=False)
    check_tensor("correspondences", correspondences, (torch.int32, torch.int64), ndim=2)
    check_same_device(src_points=src_points, tgt_points=tgt_points, correspondences=correspondences)
    if correspondences.shape[1] != 2:
        raise ValueError(f"correspondences must have shape [C, 2], got {tuple(correspondences.shape)}")
    in_range = () if correspondences.shape[0] == 0 else (
        (correspondences.min() >= 0, "correspondences holds negative indices"),
        (correspondences[:, 0].max() < src_points.shape[0],
         f"correspondences[:, 0] indexes past src_points ({src_points.shape[0]} rows)"),
        (correspondences[:, 1].max() < tgt_points.shape[0],
         f"correspondences[:, 1] indexes past tgt_points ({tgt_points.shape[0]} rows)"))
    check_values({"src_points": src_points, "tgt_points": tgt_points}, in_range)


def hypothesis_bytes(sample_size: int) -> int:
    """Device memory per hypothesis: its sample (int32), rotation and translation (float64), flag and count."""
    return 4 * sample_size + 72 + 24 + 4 + 4


def check_hypotheses(n_hypotheses, sample_size: int) -> int:
    """``n_hypotheses`` as an int in ``[1, 2^31 / sample_size]`` whose buffers fit ``MEMORY_LIMIT``."""
    n_hypotheses = check_int("n_hypotheses", n_hypotheses, 1, INDEX_LIMIT // sample_size)
    check_memory(f"the buffers of {n_hypotheses} hypotheses", n_hypotheses * hypothesis_bytes(sample_size),
                 f"n_hypotheses={n_hypotheses}")
    return n_hypotheses


def hypothesize(
    src: torch.Tensor, tgt: torch.Tensor, n_hypotheses: int, sample_size: int, edge_ratio: float, seed: int
) -> Hypotheses:
    """:class:`Hypotheses` drawn from the matched float64 rows ``src[i] <-> tgt[i]``."""
    device = src.device
    samples = torch.empty((n_hypotheses, sample_size), dtype=torch.int32, device=device)
    rotations = torch.zeros((n_hypotheses, 3, 3), dtype=torch.float64, device=device)
    translations = torch.zeros((n_hypotheses, 3), dtype=torch.float64, device=device)
    valid = torch.empty(n_hypotheses, dtype=torch.int32, device=device)
    with _warp.scoped(src) as wdevice:
        wp.launch(K.hypothesize, n_hypotheses, device=wdevice, inputs=[
            seed, sample_size, wp.float64(edge_ratio), _warp.to_warp(src, wp.vec3d), _warp.to_warp(tgt, wp.vec3d),
            _warp.to_warp(samples), _warp.to_warp(rotations, wp.mat33d), _warp.to_warp(translations, wp.vec3d),
            _warp.to_warp(valid),
        ])
    return Hypotheses(samples, rotations, translations, valid)


def score_hypotheses(
    rotations: torch.Tensor, translations: torch.Tensor, valid: torch.Tensor,
    src32: torch.Tensor, tgt32: torch.Tensor, inlier_threshold: float,
) -> torch.Tensor:
    """``[H]`` int32 inlier counts (float32 residuals ``< inlier_threshold``; 0 for rejected hypotheses)."""
    counts = torch.empty(rotations.shape[0], dtype=torch.int32, device=rotations.device)
    with _warp.scoped(src32) as wdevice:
        wp.launch(K.score, rotations.shape[0], device=wdevice, inputs=[
            _warp.to_warp(rotations, wp.mat33d), _warp.to_warp(translations, wp.vec3d), _warp.to_warp(valid),
            _warp.to_warp(src32, wp.vec3f), _warp.to_warp(tgt32, wp.vec3f), float(inlier_threshold) ** 2,
            _warp.to_warp(counts),
        ])
    return counts


def kabsch(src: torch.Tensor, tgt: torch.Tensor) -> torch.Tensor:
    """``[4, 4]`` float64 least-squares rigid transform mapping ``src`` rows onto ``tgt`` rows (float64, contiguous):
    one launch of one block."""
    transform = torch.empty((1, 4, 4), dtype=torch.float64, device=src.device)
    with _warp.scoped(src) as wdevice:
        wp.launch_tiled(K.kabsch, dim=[1], device=wdevice, block_dim=K.REFINE_BLOCK_DIM, inputs=[
            _warp.to_warp(src, wp.vec3d), _warp.to_warp(tgt, wp.vec3d), _warp.to_warp(transform, wp.mat44d)])
    return transform[0]


def _residuals2(transform: torch.Tensor, src: torch.Tensor, tgt: torch.Tensor) -> torch.Tensor:
    return (src @ transform[:3, :3].T + transform[:3, 3] - tgt).square().sum(1)


def refine(transform: torch.Tensor, src: torch.Tensor, tgt: torch.Tensor, inlier_threshold: float,
           iterations: int) -> Refit:
    """Refit (Kabsch) on the inliers of the ``[4, 4]`` float64 device ``transform``, up to ``iterations`` times: a refit
    is accepted only when its inlier set is at least as large (a refit that loses inliers is discarded and the loop
    stops), and the loop stops when the set is unchanged. One launch of one block (``kernels/ransac.py``), no host
    read: :class:`Refit` of device tensors."""
    out = torch.empty((1, 4, 4), dtype=torch.float64, device=src.device)
    inliers = torch.empty(src.shape[0], dtype=torch.bool, device=src.device)
    count = torch.empty(1, dtype=torch.int32, device=src.device)
    with _warp.scoped(src) as wdevice:
        wp.launch_tiled(K.refine, dim=[1], device=wdevice, block_dim=K.REFINE_BLOCK_DIM, inputs=[
            _warp.to_warp(src, wp.vec3d), _warp.to_warp(tgt, wp.vec3d),
            _warp.to_warp(transform.reshape(1, 4, 4), wp.mat44d), wp.float64(inlier_threshold**2), int(iterations),
            _warp.to_warp(out, wp.mat44d), _warp.to_warp(inliers), _warp.to_warp(count)])
    return Refit(out[0], inliers, count[0])


def ransac(
    src: torch.Tensor, tgt: torch.Tensor, n_hypotheses: int, sample_size: int, inlier_threshold: float,
    edge_ratio: float, seed: int, refine_iterations: int, origins: torch.Tensor | None = None,
) -> RansacFit:
    """RANSAC on matched point rows ``src[i] <-> tgt[i]`` (float64, already in a local frame): the hypotheses drawn
    and scored, the best refined on its inliers, and what the caller needs read in one host read.

    ``origins`` (``[2, 3]`` float64 on the device, or None): the frames' origins of ``src`` and ``tgt``, read with
    the rest; the transform then maps the source's frame onto the target's (``S_tgt T S_src⁻¹``).

    Returns a :class:`RansacFit`; its transform is ``None`` when no hypothesis survived or fewer than
    ``max(3, sample_size)`` correspondences were given.
    """
    info: dict = {"timings": {}}
    if src.shape[0] < max(3, sample_size):
        return RansacFit(None, torch.zeros(src.shape[0], dtype=torch.bool, device=src.device), 0.0, info)
    t0 = time.perf_counter()
    _, rotations, translations, valid = hypothesize(src, tgt, n_hypotheses, sample_size, edge_ratio, seed)
    counts = score_hypotheses(rotations, translations, valid, src.float().contiguous(), tgt.float().contiguous(),
                              inlier_threshold)
    best = torch.argmax(counts).view(1)  # the first maximum: ties go to the lowest hypothesis index
    start = torch.eye(4, dtype=torch.float64, device=src.device)  # (indexed by a 1-element tensor: a 0-d one is
    start[:3, :3], start[:3, 3] = rotations[best][0], translations[best][0]  # read to the host, a sync each)
    t1 = time.perf_counter()
    refit = refine(start, src, tgt, inlier_threshold, refine_iterations)
    rmse = (torch.where(refit.inliers, _residuals2(refit.transform, src, tgt), 0.0).sum()
            / refit.count.clamp(min=1)).sqrt()
    frames = origins.flatten() if origins is not None else torch.zeros(6, dtype=torch.float64, device=src.device)
    found = torch.cat([torch.cat([best, counts[best].long(), valid.sum()[None], refit.count.long()[None]]).double(),
                       rmse[None], frames, refit.transform.flatten()]).cpu().numpy()  # the one host read
    best_count = int(found[1])
    info.update(best_hypothesis=int(found[0]), best_count=best_count, valid_hypotheses=int(found[2]))
    info["timings"].update(hypotheses=t1 - t0, refine=time.perf_counter() - t1)  # queued; refine: to the read
    if best_count == 0:
        return RansacFit(None, torch.zeros(src.shape[0], dtype=torch.bool, device=src.device), 0.0, info)
    transform = found[11:].reshape(4, 4)
    if origins is not None:
        transform = _frame.translation(found[8:11]) @ transform @ _frame.translation(-found[5:8])
    return RansacFit(transform, refit.inliers, float(found[4]), info, int(found[3]))


def ransac_matches(
    src_points: torch.Tensor, tgt_points: torch.Tensor, matches: torch.Tensor, *, n_hypotheses: int,
    sample_size: int, inlier_threshold: float, edge_ratio: float, seed: int, refine_iterations: int,
) -> MatchFit:
    """Unchecked core of :func:`ransac_register` (the one RANSAC-on-matches rule of ``register()`` and the odometry
    front-ends; finite points, valid matches): the matched rows ``src_points[matches[:, 0]] <->
    tgt_points[matches[:, 1]]`` in float64, each set relative to its float64 box centre (so the float32 scoring does
    not depend on where the origins are; the centres stay on the device and come back in :func:`ransac`'s one read),
    then :func:`ransac`; at least 3 inliers make a transform."""
    src, tgt = src_points[matches[:, 0]].double(), tgt_points[matches[:, 1]].double()
    origins = None
    if matches.shape[0]:
        origins = torch.stack([0.5 * (lo + hi) for lo, hi in (torch.aminmax(src, dim=0), torch.aminmax(tgt, dim=0))])
        src, tgt = src - origins[0], tgt - origins[1]
    fit = ransac(src, tgt, n_hypotheses, sample_size, inlier_threshold, edge_ratio, seed, refine_iterations, origins)
    if fit.transform is None or fit.count < 3:
        return MatchFit(None, fit.inliers, 0.0, fit.info, fit.count)
    return MatchFit(fit.transform, fit.inliers, fit.inlier_rmse, fit.info, fit.count)


def ransac_register(
    src_points: torch.Tensor,
    tgt_points: torch.Tensor,
    correspondences: torch.Tensor,
    n_hypotheses: int = 100_000,
    sample_size: int = 3,
    inlier_threshold: float = 0.1,
    edge_length_ratio: float = 0.8,
    seed: int = 0,
    refine_iterations: int = 10,
) -> RegistrationResult:
    """Rigid transform from putative correspondences by RANSAC, all hypotheses in parallel.

    Each hypothesis draws ``sample_size`` distinct correspondences (counter-based RNG seeded by
    ``(seed, hypothesis index)``), is rejected unless every sample edge has similar lengths in both clouds
    (``min/max length ratio >= edge_length_ratio``) and the sample is non-degenerate, and is fitted by Kabsch
    in float64. Every correspondence is scored against every hypothesis (float32 residual
    ``< inlier_threshold``); the hypothesis with most inliers wins (ties: lowest index), then is refitted on
    its inliers for up to ``refine_iterations`` rounds (float64). Deterministic for a seed, on any device.

    Args:
        src_points: ``[N, 3]`` float32/float64 source points, on ``cpu`` or ``cuda``.
        tgt_points: ``[M, 3]`` target points, same device.
        correspondences: ``[C, 2]`` int32/int64 (source row, target row), same device.
        n_hypotheses: number of hypotheses (> 0); memory is ``104 + 4·sample_size`` bytes each, at most
            ``MEMORY_LIMIT`` (2 GiB) in all (about 18 M hypotheses of 3), else ``ValueError`` before allocating.
        sample_size: correspondences per hypothesis, in ``[3, 64]``.
        inlier_threshold: inlier residual distance (> 0, the points' units).
        edge_length_ratio: edge-length similarity in ``[0, 1]`` (0 disables the check).
        seed: RNG seed in ``[0, 2^31)``.
        refine_iterations: refit rounds on the inliers (>= 0).

    Both point sets are taken relative to their float64 box centres before the float32 scoring.

    Returns:
        :class:`~kdd_warp.RegistrationResult`: 4×4 float64 ``T_target_source``; ``inliers`` the ``[I, 2]``
        int64 correspondences within the threshold; ``fitness = I / C``; ``inlier_rmse``; ``converged`` is
        False (identity transform) when fewer than ``max(3, sample_size)`` correspondences are given or no
        hypothesis survives; ``info`` holds the best hypothesis index and its float32 count.
    """
    _check_inputs(src_points, tgt_points, correspondences)
    sample_size = check_int("sample_size", sample_size, 3, MAX_SAMPLE_SIZE)
    n_hypotheses = check_hypotheses(n_hypotheses, sample_size)
    inlier_threshold = check_positive("inlier_threshold", inlier_threshold)
    edge_length_ratio = check_number("edge_length_ratio", edge_length_ratio, 0.0, 1.0)
    seed = check_int("seed", seed, 0, SEED_LIMIT - 1)
    refine_iterations = check_int("refine_iterations", refine_iterations, 0, INDEX_LIMIT)
    pairs = correspondences.long()
    fit = ransac_matches(src_points, tgt_points, pairs, n_hypotheses=n_hypotheses, sample_size=sample_size,
                         inlier_threshold=inlier_threshold, edge_ratio=edge_length_ratio, seed=seed,
                         refine_iterations=refine_iterations)
    info = dict(fit.info)
    timings = info.pop("timings")
    if fit.transform is None:
        return RegistrationResult(timings=timings, info=info)
    return RegistrationResult(
        transformation=fit.transform,
        inliers=pairs[fit.inliers].cpu().numpy(),
        fitness=fit.count / pairs.shape[0],
        inlier_rmse=fit.inlier_rmse,
        converged=True,
        timings=timings,
        info=info,
    )
