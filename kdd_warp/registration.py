"""Global registration of two point clouds: voxel downsampling → normals → descriptors → mutual matching →
RANSAC → point-to-plane ICP refinement."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal, get_args

import numpy as np
import torch

from . import _frame, _warp
from ._checks import as_points, check_bool, check_device, check_int, check_positive, check_same_device
from ._timing import stage
from .models.tckdd import checkpoint_path, shipped_weights
from .ops.fpfh import describe_fpfh
from .ops.icp import icp
from .ops.matching import match_descriptors
from .ops.normals import DEFAULT_NEIGHBORS, normals_within
from .ops.ransac import SEED_LIMIT, check_hypotheses, ransac_register
from .ops.subsample import first_rows, subsample, table_capacity, voxel_counts
from .result import Features, RegistrationResult

Descriptor = Literal["auto", "fpfh", "tckdd"]
DESCRIPTORS: tuple[str, ...] = get_args(Descriptor)
TARGET_POINTS = 5000  # the automatic voxel size leaves about this many source points
NORMAL_RADIUS, FEATURE_RADIUS, INLIER_THRESHOLD = 2.0, 5.0, 1.5  # in voxels (Open3D's global pipeline)
FEATURE_NEIGHBORS = 100  # Open3D's recipe; normals take normals.DEFAULT_NEIGHBORS (30)
ICP_STAGES = ((0.5, 1.5), (0.25, 0.5))  # (ICP subsampling voxel, correspondence distance) in voxels
LIDAR_EXTENT = 20.0  # metres: wider clouds use TCKDD's "kitti" preset, smaller ones "3dmatch"
TCKDD_KEYPOINTS = 5000  # most salient level-0 points matched per cloud (recall 1.00 at 5000, bench/RESULTS.md)
BISECTION_STEPS = 40  # auto_voxel_size's bisection steps at most
# auto_voxel_size's steps counted a host read: on CUDA 4 (15 sizes; launches and reads cost most there), on the CPU's
# one Warp thread 1 (the work does); within BISECTION_BYTES of tables (fewer steps a read for big clouds)
BISECTION_DEPTH = {"cpu": 1, "cuda": 4}
BISECTION_BYTES = 1 << 28


def _bisection_mids(lo: float, hi: float, depth: int) -> list[float]:
    """The log-sizes a bisection of ``[lo, hi]`` may try in its next ``depth`` steps, as a binary heap: node ``i``'s
    mid, then ``2i + 1`` (the step that keeps ``[lo, mid]``) and ``2i + 2`` (keeps ``[mid, hi]``)."""
    mids, spans = [], [(lo, hi)]
    for _ in range(2**depth - 1):
        a, b = spans.pop(0)
        mid = 0.5 * (a + b)
        mids.append(mid)
        spans += [(a, mid), (mid, b)]
    return mids


def auto_voxel_size(points: torch.Tensor, target_points: int = TARGET_POINTS) -> float:
    """The voxel size (bisected in log scale, ±5 %) that leaves about ``target_points`` points. The next
    ``BISECTION_DEPTH[device type]`` steps' candidate sizes are counted at once
    (:func:`~kdd_warp.ops.subsample.voxel_counts`, one host read), and the bisection walks them: the same steps
    and answer as counting one size a step."""
    return _auto_voxel_size(points, _extent(points), target_points)


def _extent(points: torch.Tensor) -> float:
    """The diagonal of a non-empty cloud's bounding box (one host read), in the cloud's dtype."""
    return float((points.max(0).values - points.min(0).values).norm())


def _box_extent(lo: list[float], hi: list[float], dtype: torch.dtype) -> float:
    """:func:`_extent` of a cloud of ``dtype`` from its bounds ``[lo, hi]`` (read already): the difference and its
    norm in ``dtype``."""
    return float((torch.tensor(hi, dtype=dtype) - torch.tensor(lo, dtype=dtype)).norm())


def _auto_voxel_size(points: torch.Tensor, extent: float, target_points: int = TARGET_POINTS) -> float:
    """:func:`auto_voxel_size` of ``points`` whose bounding-box diagonal ``extent`` the caller has read."""
    n = points.shape[0]
    if n <= target_points or extent == 0.0:
        return max(extent, 1e-6) / math.sqrt(max(n, 1))
    lo, hi = math.log(extent * 1e-5), math.log(extent)
    fits = int(math.log2(BISECTION_BYTES / (8 * table_capacity(n)) + 1))
    depth = max(1, min(BISECTION_DEPTH[points.device.type], fits))
    steps = 0
    while True:
        mids = _bisection_mids(lo, hi, depth)
        counts = voxel_counts(points, [math.exp(m) for m in mids])
        node = 0
        for _ in range(depth):
            mid, count = mids[node], counts[node]
            steps += 1
            if abs(count - target_points) <= 0.05 * target_points or steps == BISECTION_STEPS:
                return math.exp(mid)
            lo, hi = (mid, hi) if count > target_points else (lo, mid)
            node = 2 * node + (2 if count > target_points else 1)


def tckdd_weights(points: torch.Tensor, weights: str | Path | None = None) -> Path:
    """The TCKDD checkpoint to use: ``weights`` (a path; a bare file name is looked up in ``models/weights``),
    by default the shipped weights for the cloud's scale, ``models/weights/tckdd_{preset}.pt``."""
    if weights is not None:
        path = checkpoint_path(weights)
        if not path.is_file():
            raise FileNotFoundError(f"weights: TCKDD checkpoint {path} does not exist")
        return path
    extent = _extent(points) if points.shape[0] else 0.0
    return shipped_weights("kitti" if extent > LIDAR_EXTENT else "3dmatch")


def _describe_fpfh(points: torch.Tensor, voxel: float, viewpoint: tuple[float, float, float]) -> Features:
    """The barycentre subsample and its FPFH (normals within ``2·voxel`` facing ``viewpoint``, ``5·voxel``
    histograms)."""
    return Features(points, describe_fpfh(points, NORMAL_RADIUS * voxel, FEATURE_RADIUS * voxel, FEATURE_NEIGHBORS,
                                          viewpoint))


def _describe_tckdd(points: torch.Tensor, weights: Path) -> Features:
    """The ``TCKDD_KEYPOINTS`` most salient points of the network's own level-0 grid of ``points`` and their
    descriptors (the checkpoint loaded once per process and device, averaged over its own rotations)."""
    from .models.keypoints import keypoint_rows
    from .models.tckdd import load_cached

    level0, descriptors, saliency = load_cached(weights, points.device).describe(points)
    rows = keypoint_rows(level0, saliency, min(TCKDD_KEYPOINTS, level0.shape[0]))  # the network's outputs: no read
    return Features(level0[rows], descriptors[rows])


def _refine(source, target, init: np.ndarray, voxel: float, distance: float) -> RegistrationResult:
    """One point-to-plane ICP stage on both clouds' first-point subsamples at ``voxel`` (taken as one stacked batch:
    one host read for both; the exact common dtype, so the voxels are each cloud's own)."""
    dtype = torch.promote_types(source.dtype, target.dtype)
    rows, (src_voxels, _) = first_rows(torch.cat([source.to(dtype), target.to(dtype)]), voxel,
                                       [source.shape[0], target.shape[0]])
    src_rows, tgt_rows = rows[:src_voxels], rows[src_voxels:] - source.shape[0]
    tgt = target[tgt_rows]
    normals = normals_within(tgt, NORMAL_RADIUS * voxel, DEFAULT_NEIGHBORS)
    result = icp(source[src_rows], tgt, init=init, max_correspondence_distance=distance, target_normals=normals)
    pairs = _warp.to_device(result.inliers, torch.int64, source.device)
    result.inliers = torch.stack([src_rows[pairs[:, 0]], tgt_rows[pairs[:, 1]]], 1).cpu().numpy()
    return result


def register(
    source,
    target,
    descriptor: Descriptor = "auto",
    voxel_size: float | None = None,
    *,
    n_hypotheses: int = 100_000,
    mutual: bool = True,
    refine: bool = True,
    seed: int = 0,
    device: str | torch.device | None = None,
    weights: str | Path | None = None,
) -> RegistrationResult:
    """Global registration of ``source`` onto ``target``, from no initial guess.

    Pipeline: both clouds are described — FPFH: their voxel barycentres at ``voxel``, on normals from a
    ``2·voxel`` PCA with a ``5·voxel`` feature radius; TCKDD: the ``TCKDD_KEYPOINTS`` most salient points of the
    network's own level-0 grid (the barycentres at its preset's voxel, 0.3 m for ``"kitti"``, whatever ``voxel``
    is) of each whole cloud — matched (mutual nearest neighbours), registered by :func:`~kdd_warp.ransac_register`
    (inlier threshold ``1.5·voxel``) and refined by two point-to-plane :func:`~kdd_warp.icp` stages on
    subsamples of the original points (``voxel/2`` with correspondences within ``1.5·voxel``, then ``voxel/4``
    within ``0.5·voxel``).

    Args:
        source, target: ``[N, 3]`` float32/float64 torch tensors (``cpu`` or ``cuda``), numpy arrays or
            Open3D point clouds.
        descriptor: ``"fpfh"``, ``"tckdd"`` (shipped TCKDD weights for the cloud's scale, see
            :func:`tckdd_weights`; its ``TCKDD_KEYPOINTS`` most salient points are matched) or ``"auto"``: TCKDD
            on CUDA when such weights are shipped (or ``weights`` is given), else FPFH — on a CPU the network's
            rotation-averaged passes take 10-20 s a LiDAR pair against FPFH's ~1 s at the same recall.
        weights: TCKDD checkpoint for ``"tckdd"``/``"auto"`` instead of the default: a path, or a bare file
            name in ``kdd_warp/models/weights`` (e.g. ``"tckdd_kitti.pt"``); ``FileNotFoundError`` when it does
            not exist, ``ValueError`` naming it when it is not a TCKDD checkpoint (never a silent FPFH fallback).
        voxel_size: subsampling voxel (> 0); default: the size leaving about 5000 source points.
        n_hypotheses: RANSAC hypotheses (an int, at most ``MEMORY_LIMIT`` of buffers, see
            :func:`~kdd_warp.ransac_register`); mutual: mutual matching, refine: run ICP (bools); seed: RANSAC
            seed (an int in ``[0, 2^31)``). All are checked before any work.
        device: where numpy/Open3D inputs go (default ``cpu``; ``cpu`` or an available ``cuda[:N]``); torch
            inputs must already be there.

    Returns:
        :class:`~kdd_warp.RegistrationResult`: 4×4 float64 ``T_target_source``; after ICP, ``inliers`` are
        ``(source row, target row)`` pairs of the original clouds with ICP's ``fitness`` and ``inlier_rmse``
        (without ICP, RANSAC's on the descriptor points). ``converged`` is RANSAC's: False (identity) when
        too few correspondences support a transform. ``timings`` per stage (``downsample`` with FPFH only: TCKDD
        subsamples inside ``describe``); ``info`` holds ``voxel_size``,
        ``descriptor``, ``correspondences`` and the RANSAC and per-stage ICP summaries. A degenerate ICP
        stage keeps the previous estimate. Every stage runs on the clouds minus the target's bounding-box centre
        (float64), so the result does not depend on where the origin is.
    """
    timings: dict[str, float] = {}
    with stage(timings, "total"):
        result = _register(source, target, descriptor, voxel_size, n_hypotheses, mutual, refine, seed, device,
                           weights, timings)
    result.timings = timings
    return result


def _register(source, target, descriptor: Descriptor, voxel_size: float | None, n_hypotheses: int, mutual: bool,
              refine: bool, seed: int, device, weights, timings: dict[str, float]) -> RegistrationResult:
    """:func:`register`'s checks and stages; each stage's seconds go into ``timings``."""
    device = None if device is None else check_device("device", device)
    n_hypotheses = check_hypotheses(n_hypotheses, 3)
    mutual, refine = check_bool("mutual", mutual), check_bool("refine", refine)
    seed = check_int("seed", seed, 0, SEED_LIMIT - 1)
    src = as_points("source", source, device)
    tgt = as_points("target", target, device)
    check_same_device(source=src, target=tgt)
    if descriptor not in DESCRIPTORS:
        raise ValueError(f"descriptor must be one of {DESCRIPTORS}, got {descriptor!r}")
    if weights is not None and descriptor == "fpfh":
        raise ValueError("weights is a TCKDD checkpoint: it needs descriptor='tckdd' or 'auto'")
    wants_tckdd = descriptor == "tckdd" or (descriptor == "auto" and (weights is not None or src.device.type == "cuda"))
    weights = tckdd_weights(src, weights) if wants_tckdd else None  # the shipped one's choice reads the extent
    if descriptor == "tckdd" and not weights.is_file():
        raise ValueError(f"descriptor='tckdd' needs shipped weights at {weights}, which do not exist")
    if min(src.shape[0], tgt.shape[0]) < 3:
        return RegistrationResult()
    voxel_size = None if voxel_size is None else check_positive("voxel_size", voxel_size)
    # both clouds checked in one read: the source's extent sizes the voxel, every stage runs in a local frame at the
    # target's box centre
    source_box, target_box = _frame.many_bounds([src, tgt], ["source", "target"])
    voxel = _auto_voxel_size(src, _box_extent(*source_box, src.dtype)) if voxel_size is None else voxel_size
    origin = _frame.centre(*target_box)
    src, tgt = _frame.local(src, origin, src.dtype), _frame.local(tgt, origin, tgt.dtype)
    sensor = tuple(-v for v in origin)  # normals still face the input frame's origin (the sensor)
    use_tckdd = wants_tckdd and (descriptor == "tckdd" or weights.is_file())

    if use_tckdd:  # the network subsamples the whole (local-frame) cloud to its own level-0 grid
        with stage(timings, "describe"):
            src_features, tgt_features = _describe_tckdd(src, weights), _describe_tckdd(tgt, weights)
    else:
        with stage(timings, "downsample"):
            src_down = subsample(src, voxel, [src.shape[0]], "barycenter")[0]
            tgt_down = subsample(tgt, voxel, [tgt.shape[0]], "barycenter")[0]
        with stage(timings, "describe"):
            src_features = _describe_fpfh(src_down, voxel, sensor)
            tgt_features = _describe_fpfh(tgt_down, voxel, sensor)
    with stage(timings, "match"):
        pairs = match_descriptors(src_features.descriptors.float(), tgt_features.descriptors.float(), mutual=mutual)
    coarse = ransac_register(src_features.keypoints, tgt_features.keypoints, pairs, n_hypotheses=n_hypotheses,
                             inlier_threshold=INLIER_THRESHOLD * voxel, seed=seed)
    timings["ransac"] = sum(coarse.timings.values())
    info = {"voxel_size": voxel, "descriptor": "tckdd" if use_tckdd else "fpfh", "correspondences": len(pairs),
            "ransac": {"fitness": coarse.fitness, "inliers": len(coarse.inliers), **coarse.info}}
    result = coarse
    if refine and coarse.converged:
        info["icp"] = []
        with stage(timings, "icp"):
            for stage_voxel, stage_distance in ICP_STAGES:
                fine = _refine(src, tgt, result.transformation, stage_voxel * voxel, stage_distance * voxel)
                info["icp"].append({"fitness": fine.fitness, "converged": fine.converged, **fine.info})
                if fine.info.get("degenerate", False):
                    break
                result = RegistrationResult(fine.transformation, fine.inliers, fine.fitness, fine.inlier_rmse, True)
    result.transformation = _frame.to_world(result.transformation, origin)
    result.info = info
    return result
