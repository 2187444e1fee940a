"""Nearest-neighbour matching of descriptors (L2 or cosine), tiled so no full distance matrix is built.

Dense descriptors (33 to a few hundred dimensions) are matched brute force with torch matmuls over row
tiles of ``desc_src``: each tile yields its rows' nearest targets and, for the mutual test, updates the
running nearest source of every target. The tile holds at most ``TILE_ELEMENTS`` scores (a few MB: it stays
in cache through the four passes over it).

On CUDA, float32 descriptors take a tensor-core path (:func:`nearest_pairs_split`): each operand is split into a
TF32 part and its float32 remainder, and one TF32 ``addmm`` of the augmented operands
``[a_hi, a_lo, a_hi, |a|²_hi, |a|²_lo] · [−2b_hi, −2b_hi, −2b_lo, 1, 1]ᵀ + |b|²`` gives the tile's full squared
distances (only the ``lo·lo`` products are dropped: the error stays within :func:`split_tolerance`, float32's own
rounding of the expansion), so the row and column minima read the tile once each. Tiles of
``CUDA_TILE_ELEMENTS`` scores keep the launches per call few.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import NamedTuple

import torch

from .._checks import (
    check_bool,
    check_positive,
    check_same_device,
    check_same_dtype,
    check_tensor,
    check_values,
)

METRICS = ("l2", "cosine")
TILE_ELEMENTS = 1 << 20  # 4 MB of float32 scores: 3x faster than 2^24 at 5000 x 5000 (bench/RESULTS.md)
CUDA_TILE_ELEMENTS = 1 << 24  # 64 MiB of float32 scores per CUDA tile: 7 launches per tile, ~150 tiles at 50k x 50k
_TF32_MASK = -(1 << 13)  # clears the 13 low mantissa bits of a float32: what is left is exact in TF32
GEMM_ALIGN = 8  # the split operands' columns padded to a multiple of this, zeros (3·32 + 2 = 98 columns ran
# cuBLAS's unaligned `align1` tensor-core kernel)


class NearestPairs(NamedTuple):
    """Nearest neighbours both ways: each source row's nearest ``target [Ns]`` (int64) at ``distance [Ns]``, and each
    target row's nearest ``source [Nt]`` (int64)."""

    target: torch.Tensor
    distance: torch.Tensor
    source: torch.Tensor


def _check_inputs(desc_src, desc_tgt, metric, max_distance) -> float | None:
    check_tensor("desc_src", desc_src, ndim=2, finite=False)
    check_tensor("desc_tgt", desc_tgt, ndim=2, finite=False)
    check_same_device(desc_src=desc_src, desc_tgt=desc_tgt)
    check_values({"desc_src": desc_src, "desc_tgt": desc_tgt})  # one host read for both
    check_same_dtype(desc_src=desc_src, desc_tgt=desc_tgt)
    if desc_src.shape[1] != desc_tgt.shape[1]:
        raise ValueError(
            f"desc_src has {desc_src.shape[1]} dimensions but desc_tgt has {desc_tgt.shape[1]}"
        )
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {METRICS}, got {metric!r}")
    return None if max_distance is None else check_positive("max_distance", max_distance)


def _row_scores(a: torch.Tensor, b_t: torch.Tensor, b_sq: torch.Tensor | None) -> torch.Tensor:
    """A tile's scores, ordered as each row's distances to the targets: ``|b|² − 2a·b`` (L2, ``b_sq`` given; a
    row's squared distances less its ``|a|²``) or ``−a·b`` (cosine on unit rows; the distance less 1). One
    ``addmm``: no other full-tile pass."""
    if b_sq is None:
        return torch.mm(a, b_t).neg_()
    return torch.addmm(b_sq, a, b_t, alpha=-2.0)


@contextlib.contextmanager
def _tf32_matmuls() -> Iterator[None]:
    """TF32 tensor cores for the float32 matmuls inside (restored after)."""
    saved = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = True
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32 = saved


def split_tolerance(dim: int) -> float:
    """The bound on ``|computed − exact|`` of a squared distance (L2) or ``−a·b`` (cosine) from
    :func:`nearest_pairs_split`, relative to ``|a|² + |b|²``: float32 accumulation over the ``3·dim + 2`` terms
    (``γ_K``) and the TF32 rounding of the low parts and the dropped ``lo·lo`` products (``2^-19``)."""
    return (3 * dim + 2) * 2.0**-24 + 2.0**-19


def _split(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(hi, lo)`` with ``hi + lo == x`` exactly: ``hi`` is ``x`` (float32) rounded toward zero to TF32."""
    hi = (x.view(torch.int32) & _TF32_MASK).view(torch.float32)
    return hi, x - hi


def _split_operands(a: torch.Tensor, b: torch.Tensor, l2: bool):
    """``(lhs [Ns, K], rhs_t [K, Nt], bias [Nt] or None)`` whose ``addmm`` is each pair's score: the squared
    distance (L2) or ``−a·b`` (cosine)."""
    (a_hi, a_lo), (b_hi, b_lo) = _split(a), _split(b)
    scale = -2.0 if l2 else -1.0  # a power of two: the scaled parts stay exact in TF32
    lhs, rhs = [a_hi, a_lo, a_hi], [b_hi * scale, b_hi * scale, b_lo * scale]
    bias = None
    if l2:
        ones = torch.ones((b.shape[0], 2), dtype=b.dtype, device=b.device)
        lhs.extend(_split(a.square().sum(1, keepdim=True)))
        rhs.append(ones)
        bias = b.square().sum(1)
    pad = -sum(part.shape[1] for part in lhs) % GEMM_ALIGN  # zero columns: the same products, aligned rows
    if pad:
        lhs.append(a.new_zeros((a.shape[0], pad)))
        rhs.append(b.new_zeros((b.shape[0], pad)))
    return torch.cat(lhs, 1), torch.cat(rhs, 1).T, bias


def nearest_pairs_split(a: torch.Tensor, b: torch.Tensor, l2: bool, tile_elements: int) -> NearestPairs:
    """:func:`nearest_pairs` of float32 rows (unit rows for cosine) by the split product on TF32 tensor cores
    (plain float32 where there are none): one ``addmm`` per tile of full scores, its row minima, its column minima
    against the running nearest source of every target. Ties go to the lowest index; a nearest row may differ
    from the exact one only where the two candidates' scores are within twice :func:`split_tolerance` (relative to
    ``|a|² + |b|²``)."""
    n_src, n_tgt = a.shape[0], b.shape[0]
    lhs, rhs_t, bias = _split_operands(a, b, l2)
    rows = max(1, min(n_src, tile_elements // max(n_tgt, 1)))
    buffer = torch.empty((rows, n_tgt), dtype=a.dtype, device=a.device)
    nearest = torch.empty(n_src, dtype=torch.int64, device=a.device)
    distance = torch.empty(n_src, dtype=a.dtype, device=a.device)
    back_score = torch.full((n_tgt,), torch.inf, dtype=a.dtype, device=a.device)
    back = torch.zeros(n_tgt, dtype=torch.int64, device=a.device)
    with _tf32_matmuls():
        for r0 in range(0, n_src, rows):
            r1 = min(r0 + rows, n_src)
            scores = buffer[: r1 - r0]
            if bias is None:
                torch.mm(lhs[r0:r1], rhs_t, out=scores)
            else:
                torch.addmm(bias, lhs[r0:r1], rhs_t, out=scores)
            torch.min(scores, 1, out=(distance[r0:r1], nearest[r0:r1]))
            col_score, col_row = scores.min(0)
            better = col_score < back_score  # strict: an earlier tile (lower source index) keeps ties
            torch.where(better, col_score, back_score, out=back_score)
            torch.where(better, col_row + r0, back, out=back)
    return NearestPairs(nearest, distance.clamp_min_(0.0).sqrt_() if l2 else distance.add_(1.0), back)


@torch.no_grad()
def nearest_pairs(desc_src: torch.Tensor, desc_tgt: torch.Tensor, metric: str) -> NearestPairs:
    """Unchecked core: :class:`NearestPairs` ``(target [Ns], distance [Ns], source [Nt])``, with no gradient
    (descriptors that require one are read as they are).

    Ties go to the lowest index. Distances are Euclidean (``"l2"``) or ``1 − cos`` (``"cosine"``). float32 on CUDA
    goes through :func:`nearest_pairs_split`; otherwise, per tile of
    source rows: one ``addmm`` of scores, the row minima, then (L2: the rows' ``|a|²`` added in place) the column
    minima against the running nearest source of every target — four passes over a tile small enough to stay in
    cache.
    """
    a, b = desc_src, desc_tgt
    if metric == "cosine":
        a = torch.nn.functional.normalize(a, dim=1)
        b = torch.nn.functional.normalize(b, dim=1)
    l2 = metric == "l2"
    if a.is_cuda and a.dtype == torch.float32:
        return nearest_pairs_split(a.contiguous(), b.contiguous(), l2, CUDA_TILE_ELEMENTS)
    a_sq = a.square().sum(1) if l2 else None
    b_sq = b.square().sum(1) if l2 else None
    b_t = b.T
    n_src, n_tgt = a.shape[0], b.shape[0]
    nearest = torch.empty(n_src, dtype=torch.int64, device=a.device)
    distance = torch.empty(n_src, dtype=a.dtype, device=a.device)
    back_score = torch.full((n_tgt,), torch.inf, dtype=a.dtype, device=a.device)
    back = torch.zeros(n_tgt, dtype=torch.int64, device=a.device)
    rows = max(1, TILE_ELEMENTS // max(n_tgt, 1))
    for r0 in range(0, n_src, rows):
        r1 = min(r0 + rows, n_src)
        scores = _row_scores(a[r0:r1], b_t, b_sq)
        torch.min(scores, 1, out=(distance[r0:r1], nearest[r0:r1]))
        if l2:  # column scores: |a|² − 2a·b + |b|² less the column's constant |b|²
            distance[r0:r1] += a_sq[r0:r1]
            scores += a_sq[r0:r1, None]
        col_score, col_row = scores.min(0)
        better = col_score < back_score  # strict: an earlier tile (lower source index) keeps ties
        back_score = torch.where(better, col_score, back_score)
        back = torch.where(better, col_row + r0, back)
    return NearestPairs(nearest, distance.clamp_min_(0.0).sqrt_() if l2 else distance.add_(1.0), back)


def is_mutual(nearest: NearestPairs) -> torch.Tensor:
    """``[Ns]`` bool: the source row is its nearest target's nearest source (the mutual check)."""
    return nearest.source[nearest.target] == torch.arange(nearest.target.shape[0], device=nearest.target.device)


def as_pairs(nearest: NearestPairs, keep: torch.Tensor) -> torch.Tensor:
    """``[C, 2]`` int64 (source row, its nearest target) of the kept source rows, ordered by source row."""
    source = torch.nonzero(keep, as_tuple=True)[0]
    return torch.stack([source, nearest.target[source]], dim=1)


def mutual_pairs(desc_src: torch.Tensor, desc_tgt: torch.Tensor, metric: str = "l2") -> torch.Tensor:
    """Unchecked core of :func:`match_descriptors` with ``mutual=True``: ``[C, 2]`` int64 mutual nearest
    neighbours (source row, target row), ordered by source row (non-empty inputs)."""
    nearest = nearest_pairs(desc_src, desc_tgt, metric)
    return as_pairs(nearest, is_mutual(nearest))


def match_descriptors(
    desc_src: torch.Tensor,
    desc_tgt: torch.Tensor,
    mutual: bool = True,
    metric: str = "l2",
    max_distance: float | None = None,
) -> torch.Tensor:
    """Nearest-neighbour correspondences between two descriptor sets.

    Args:
        desc_src: ``[Ns, D]`` float32/float64 descriptors, on ``cpu`` or ``cuda``.
        desc_tgt: ``[Nt, D]``, same dtype and device.
        mutual: keep a pair only when each is the other's nearest neighbour (a bool: ``TypeError`` otherwise).
        metric: ``"l2"`` (Euclidean) or ``"cosine"`` (distance ``1 − cos``; zero rows have ``cos = 0``).
        max_distance: drop pairs farther apart than this (> 0), in the metric's distance.

    Returns:
        ``[C, 2]`` int64 (source index, target index) on the input device, ordered by source index; ties
        go to the lowest index. Distances are computed in the descriptors' dtype (L2 by the expansion
        ``|a|² − 2a·b + |b|²``, so float32 near-ties may resolve either way); float32 on CUDA by a split product on
        TF32 tensor cores, within :func:`split_tolerance` of float32 (:func:`nearest_pairs_split`).
    """
    max_distance = _check_inputs(desc_src, desc_tgt, metric, max_distance)
    mutual = check_bool("mutual", mutual)
    if desc_src.shape[0] == 0 or desc_tgt.shape[0] == 0:
        return torch.zeros((0, 2), dtype=torch.int64, device=desc_src.device)
    nearest = nearest_pairs(desc_src, desc_tgt, metric)
    keep = is_mutual(nearest) if mutual else torch.ones_like(nearest.target, dtype=torch.bool)
    if max_distance is not None:
        keep &= nearest.distance <= max_distance
    return as_pairs(nearest, keep)
