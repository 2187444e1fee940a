"""Trajectory metrics: the KITTI odometry benchmark errors, absolute trajectory error, relative pose error.

Poses are ``[M, 4, 4]`` float64 arrays of ``T_world_sensor``; ground truth and estimate are matched by
index (:func:`associate` pairs them by timestamp first, as evo does for TUM files). The KITTI errors follow the
official devkit (``evaluate_odometry.cpp``): segments start every
``step`` frames, a segment of length ``L`` ends at the first frame whose travelled distance exceeds
the start's by more than ``L``, and per segment the relative pose error is divided by ``L``; the
averages are over all segments of all lengths.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..datasets.io import check_text_file, read_kitti_poses, read_tum_poses, write_kitti_poses, write_tum_poses
from ..se3 import rotation_angles

KITTI_LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
ALIGNMENTS = ("se3", "sim3", "none")  # ATE alignment of the estimate onto the ground truth (evo: -a, -a -s, none)

__all__ = [
    "KITTI_LENGTHS", "KittiErrors", "kitti_errors", "absolute_trajectory_error", "relative_pose_error",
    "umeyama", "trajectory_metrics", "read_poses", "associate", "aligned_position_errors", "ALIGNMENTS",
    "read_kitti_poses", "write_kitti_poses", "read_tum_poses",
    "write_tum_poses",
]


@dataclass
class KittiErrors:
    """KITTI odometry errors.

    Attributes:
        translation_pct: mean translation error over all segments, % of segment length.
        rotation_deg_per_100m: mean rotation error over all segments, degrees per 100 m.
        lengths: the segment lengths used (m).
        standard: True for KITTI's 100–800 m; False when the sequence was too short and shorter
            segments (10 %–80 % of its length) were used instead, which is not comparable to KITTI.
        per_length: per segment length ``(translation %, rotation °/100 m, segment count)``.
        n_segments: segments evaluated.
    """

    translation_pct: float
    rotation_deg_per_100m: float
    lengths: tuple[float, ...]
    standard: bool
    per_length: dict[float, tuple[float, float, int]] = field(default_factory=dict)
    n_segments: int = 0

    def label(self) -> str:
        kind = "KITTI segments" if self.standard else "SHORT segments (not comparable to KITTI's 100-800 m)"
        return f"{kind} {self.lengths[0]:g}-{self.lengths[-1]:g} m, {self.n_segments} segments"


def _check_pair(gt: np.ndarray, est: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    gt, est = np.asarray(gt, dtype=np.float64), np.asarray(est, dtype=np.float64)
    for name, p in (("gt", gt), ("est", est)):
        if p.ndim != 3 or p.shape[1:] != (4, 4):
            raise ValueError(f"{name} must have shape [M, 4, 4], got {p.shape}")
        if not np.isfinite(p).all():
            raise ValueError(f"{name} contains NaN or inf")
    if gt.shape[0] != est.shape[0]:
        raise ValueError(f"gt has {gt.shape[0]} poses but est has {est.shape[0]}")
    if gt.shape[0] < 2:
        raise ValueError(f"need at least 2 poses, got {gt.shape[0]}")
    return gt, est


def _relative(poses: np.ndarray, first: np.ndarray, last: np.ndarray) -> np.ndarray:
    return np.linalg.inv(poses[first]) @ poses[last]


def kitti_errors(gt: np.ndarray, est: np.ndarray, lengths: tuple[float, ...] | None = None,
                 step: int = 10) -> KittiErrors:
    """KITTI translation (%) and rotation (°/100 m) errors, averaged over segments of ``lengths`` metres.

    With ``lengths=None`` the KITTI lengths are used; a sequence too short for the 100 m segments gets
    lengths of 10 %, 20 %, ..., 80 % of its path instead, and ``standard=False`` says so.
    """
    gt, est = _check_pair(gt, est)
    if step <= 0:
        raise ValueError(f"step must be > 0, got {step}")
    if lengths is not None and (not lengths or min(lengths) <= 0):
        raise ValueError(f"lengths must be > 0, got {lengths}")
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1))])
    standard = lengths is None
    if lengths is None:
        lengths = KITTI_LENGTHS
        if dist[-1] <= lengths[0]:
            standard = False
            lengths = tuple(v for v in (float(np.round(dist[-1] * k / 10.0, 1)) for k in range(1, 9)) if v > 0)
    if dist[-1] <= 0:
        raise ValueError("the ground truth does not move: no segment can be evaluated")
    if not lengths:
        raise ValueError(f"the ground-truth path is {dist[-1]:.2f} m: too short for any KITTI segment (on a path "
                         "under 100 m the segments are 10 %, 20 %, ... of it, rounded to 0.1 m: here 0 m)")
    starts = np.arange(0, gt.shape[0], step)
    per_length, t_all, r_all = {}, [], []
    for length in lengths:
        # devkit lastFrameFromSegmentLength: the first frame with dist > dist[first] + length
        last = np.searchsorted(dist, dist[starts] + length, side="right")
        ok = last < gt.shape[0]
        first, last = starts[ok], last[ok]
        if first.size == 0:
            continue
        error = np.linalg.inv(_relative(est, first, last)) @ _relative(gt, first, last)
        t_err = np.linalg.norm(error[:, :3, 3], axis=1) / length
        r_err = rotation_angles(error[:, :3, :3]) / length
        per_length[float(length)] = (100.0 * t_err.mean(), np.degrees(r_err.mean()) * 100.0, int(first.size))
        t_all.append(t_err)
        r_all.append(r_err)
    if not t_all:
        raise ValueError(f"no segment of lengths {lengths} fits a path of {dist[-1]:.1f} m")
    t_all, r_all = np.concatenate(t_all), np.concatenate(r_all)
    return KittiErrors(100.0 * t_all.mean(), np.degrees(r_all.mean()) * 100.0, tuple(float(v) for v in lengths),
                       standard, per_length, int(t_all.size))


def umeyama(source: np.ndarray, target: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, float]:
    """Least-squares ``(T, s)`` with ``target ≈ s·R·source + t`` (Umeyama 1991); ``T`` is 4×4 (R, t)."""
    mu_s, mu_t = source.mean(0), target.mean(0)
    xs, xt = source - mu_s, target - mu_t
    cov = xt.T @ xs / source.shape[0]
    u, d, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    r = u @ sign @ vt
    var = (xs**2).sum() / source.shape[0]
    scale = float(np.trace(np.diag(d) @ sign) / var) if with_scale and var > 0 else 1.0
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = r, mu_t - scale * r @ mu_s
    return t, scale


def aligned_position_errors(gt: np.ndarray, est: np.ndarray,
                            align: str = "se3") -> tuple[np.ndarray, np.ndarray, float]:
    """``(aligned estimated positions [M, 3], position errors [M] (m), scale)`` after aligning ``est`` onto ``gt`` by
    Umeyama on the positions: ``"se3"`` (rotation + translation), ``"sim3"`` (and scale) or ``"none"``."""
    gt, est = _check_pair(gt, est)
    if align not in ALIGNMENTS:
        raise ValueError(f"align must be one of {ALIGNMENTS}, got {align!r}")
    t, scale = np.eye(4), 1.0
    if align != "none":
        t, scale = umeyama(est[:, :3, 3], gt[:, :3, 3], align == "sim3")
    aligned = scale * est[:, :3, 3] @ t[:3, :3].T + t[:3, 3]
    return aligned, np.linalg.norm(aligned - gt[:, :3, 3], axis=1), scale


def absolute_trajectory_error(gt: np.ndarray, est: np.ndarray, align: str = "se3") -> dict:
    """ATE: RMSE (and mean, median, max) of position errors after aligning ``est`` to ``gt`` (``align``: ``"se3"``,
    ``"sim3"`` with scale, or ``"none"``; see :func:`aligned_position_errors`). Metres."""
    _, err, scale = aligned_position_errors(gt, est, align)
    return {"rmse": float(np.sqrt((err**2).mean())), "mean": float(err.mean()), "median": float(np.median(err)),
            "max": float(err.max()), "scale": scale, "align": align}


def relative_pose_error(gt: np.ndarray, est: np.ndarray, delta: int = 1) -> dict[str, float]:
    """RPE over ``delta``-frame steps: RMSE of the translation (m) and rotation (°) of
    ``inv(gt_i⁻¹ gt_{i+Δ}) · est_i⁻¹ est_{i+Δ}``."""
    gt, est = _check_pair(gt, est)
    if delta <= 0 or delta >= gt.shape[0]:
        raise ValueError(f"delta must be in [1, {gt.shape[0] - 1}], got {delta}")
    first = np.arange(gt.shape[0] - delta)
    error = np.linalg.inv(_relative(gt, first, first + delta)) @ _relative(est, first, first + delta)
    t = np.linalg.norm(error[:, :3, 3], axis=1)
    r = np.degrees(rotation_angles(error[:, :3, :3]))
    return {"translation_rmse": float(np.sqrt((t**2).mean())), "rotation_rmse_deg": float(np.sqrt((r**2).mean())),
            "delta": delta}


def trajectory_metrics(gt: np.ndarray, est: np.ndarray, align: str = "se3") -> dict:
    """KITTI errors, ATE (aligned by ``align``) and RPE of ``est`` against ``gt`` as one JSON-ready dict. A path too
    short for any KITTI segment gives ``kitti`` values of None and the ``reason``."""
    try:
        k = kitti_errors(gt, est)
        kitti = {
            "translation_pct": k.translation_pct,
            "rotation_deg_per_100m": k.rotation_deg_per_100m,
            "segments": k.label(),
            "standard_lengths": k.standard,
            "per_length": {f"{length:g}": {"translation_pct": v[0], "rotation_deg_per_100m": v[1], "count": v[2]}
                           for length, v in k.per_length.items()},
        }
    except ValueError as e:
        _check_pair(gt, est)
        kitti = {"translation_pct": None, "rotation_deg_per_100m": None, "segments": None, "standard_lengths": False,
                 "per_length": {}, "reason": str(e)}
    return {"kitti": kitti, "ate": absolute_trajectory_error(gt, est, align), "rpe": relative_pose_error(gt, est)}


def associate(est_times: np.ndarray, gt_times: np.ndarray, max_diff: float = 0.01,
              offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Pair poses by timestamp, as evo does: each estimate time (plus ``offset``) with the nearest ground-truth time
    within ``max_diff`` seconds, one to one (a ground-truth pose goes to the nearest estimate). Returns index arrays
    ``(est_index, gt_index)``, in estimate order."""
    est_times = np.asarray(est_times, dtype=np.float64).reshape(-1) + float(offset)
    gt_times = np.asarray(gt_times, dtype=np.float64).reshape(-1)
    if not (np.isfinite(est_times).all() and np.isfinite(gt_times).all()):
        raise ValueError("timestamps contain NaN or inf")
    if not (np.isfinite(max_diff) and max_diff >= 0):
        raise ValueError(f"max_diff must be finite and >= 0, got {max_diff}")
    if est_times.size == 0 or gt_times.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    order = np.argsort(gt_times, kind="stable")
    sorted_gt = gt_times[order]
    right = np.clip(np.searchsorted(sorted_gt, est_times), 0, sorted_gt.size - 1)
    left = np.clip(right - 1, 0, sorted_gt.size - 1)
    nearest = np.where(np.abs(sorted_gt[right] - est_times) < np.abs(sorted_gt[left] - est_times), right, left)
    diff = np.abs(sorted_gt[nearest] - est_times)
    candidates = np.flatnonzero(diff <= max_diff)
    by_diff = candidates[np.argsort(diff[candidates], kind="stable")]
    _, first = np.unique(nearest[by_diff], return_index=True)
    est_index = np.sort(by_diff[first])
    return est_index, order[nearest[est_index]]


def read_poses(path: Path | str) -> tuple[np.ndarray | None, np.ndarray]:
    """A pose file in KITTI (12 numbers per line) or TUM (8) format: ``(times or None, poses [M, 4, 4])``."""
    with open(check_text_file(path, "pose file")) as f:
        first = next((line for line in f if line.strip() and not line.startswith("#")), "")
    n = len(first.split())
    if n == 12:
        return None, read_kitti_poses(path)
    if n == 8:
        return read_tum_poses(path)
    raise ValueError(f"{path}: not a KITTI (12 numbers per line) or TUM (8) pose file: {n} numbers per line")
