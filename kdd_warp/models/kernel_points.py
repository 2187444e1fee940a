"""The KPConv kernel point disposition: a centre point and ``K - 1`` points spread by repulsion.

Deterministic for a seed (float64 on the CPU, no files): points start uniformly in the unit ball, repel
each other and the centre with a ``1/d`` potential while projected back into the ball, and are finally
rescaled so that the non-centre points lie at ``ratio * radius`` from the centre on average.
"""

from __future__ import annotations

import functools

import torch

from .._checks import check_int, check_positive

MEAN_RATIO = 0.66
MAX_KERNEL_SIZE = 256  # kernel points (KPConv uses 15; the repulsion layout is O(K²))


@functools.lru_cache(maxsize=8)
def _unit_disposition(k: int, seed: int, steps: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    direction = torch.randn(k - 1, 3, generator=g, dtype=torch.float64)
    radius = torch.rand(k - 1, 1, generator=g, dtype=torch.float64) ** (1 / 3)
    x = (direction / direction.norm(dim=1, keepdim=True) * radius).requires_grad_()
    optimizer = torch.optim.Adam([x], lr=0.02)
    pairs = torch.triu_indices(k - 1, k - 1, offset=1)
    for _ in range(steps):
        optimizer.zero_grad()
        energy = (1.0 / (x[pairs[0]] - x[pairs[1]]).norm(dim=1)).sum() + (1.0 / x.norm(dim=1)).sum()
        energy.backward()
        optimizer.step()
        with torch.no_grad():
            x /= x.norm(dim=1, keepdim=True).clamp(min=1.0)
    x = x.detach()
    return torch.cat([torch.zeros(1, 3, dtype=torch.float64), x / x.norm(dim=1).mean()])


def kernel_points(k: int = 15, radius: float = 1.0, seed: int = 0, ratio: float = MEAN_RATIO,
                  steps: int = 400) -> torch.Tensor:
    """``[k, 3]`` float32 kernel points: row 0 the centre, the others at ``ratio * radius`` on average
    (``k`` in ``[1, MAX_KERNEL_SIZE]``, ``radius`` and ``ratio`` > 0, ``seed`` and ``steps`` ints >= 0)."""
    k = check_int("k", k, 1, MAX_KERNEL_SIZE)
    radius, ratio = check_positive("radius", radius), check_positive("ratio", ratio)
    seed, steps = check_int("seed", seed, 0, 2**63 - 1), check_int("steps", steps, 0)
    if k == 1:
        return torch.zeros(1, 3)
    return (_unit_disposition(k, seed, steps) * (ratio * radius)).float()
