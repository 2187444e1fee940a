"""KPConv network blocks (KPFCNN / GeoTransformer style) on stacked point clouds, unchecked (the model's layers;
:mod:`kdd_warp.nn` wraps them with checks and neighbour search).

Every block maps ``(features [N_s, C_in], q_points [M, 3], s_points [N_s, 3], neighbors [M, H])`` to
``[M, C_out]``; non-strided blocks have ``q_points is s_points``. Neighbour rows are padded with ``N_s``.
``norm`` selects the feature normalisation of a block (:data:`NORMS`): ``"group"`` (GroupNorm over all rows of the
stacked batch as one sample, the GeoTransformer convention), ``"batch"`` (BatchNorm1d over the rows), ``"layer"``
(LayerNorm of each row) or ``None``. ``samples = S > 1`` (every block's last argument) splits the rows into ``S``
equal consecutive samples that a GroupNorm normalises apart: ``S`` copies of one cloud in one pass. A
:class:`PaddedRows` there says each sample is padded after its real rows (a pyramid at fixed capacities, as a
replayed graph needs): a GroupNorm then takes its statistics over the real rows only, so they get what an unpadded
pass gives them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import warp as wp
from torch import nn

from .. import _warp
from ..kernels import group_norm as K
from ..ops.kpconv import convolve

NEGATIVE_SLOPE = 0.1
NORMS = ("group", "batch", "layer", None)


def group_count(channels: int, max_groups: int = 32) -> int:
    """The largest number of GroupNorm groups ``<= min(max_groups, channels)`` that divides ``channels``."""
    return max(g for g in range(1, min(max_groups, channels) + 1) if channels % g == 0)


def group_norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(group_count(channels), channels)


def make_norm(kind: str | None, channels: int) -> nn.Module:
    """The :data:`NORMS` ``kind`` of module for ``[N, channels]`` rows (applied by :func:`apply_norm`)."""
    if kind == "group":
        return group_norm(channels)
    if kind == "batch":
        return nn.BatchNorm1d(channels)
    if kind == "layer":
        return nn.LayerNorm(channels)
    return nn.Identity()


@dataclass(frozen=True)
class PaddedRows:
    """``samples`` equal consecutive samples of padded rows, the first ``count`` of each real (a 1-element int64
    tensor on the rows' device: a replayed graph reads it there)."""

    samples: int
    count: torch.Tensor


def apply_norm(norm: nn.Module, x: torch.Tensor, samples: int | PaddedRows = 1) -> torch.Tensor:
    """``norm`` applied to ``[N, C]`` rows; a GroupNorm sees them as ``samples`` samples ``[samples, C, N /
    samples]`` of consecutive rows (one by default), over their real rows only for :class:`PaddedRows` (padding
    rows come out finite, and unused). The other norms act row by row."""
    if not isinstance(norm, nn.GroupNorm):
        return norm(x)
    if isinstance(samples, PaddedRows):
        return masked_group_norm(norm, x, samples)
    n, c = x.shape
    y = norm(x.t().reshape(c, samples, n // samples).transpose(0, 1))  # [samples, C, n / samples]
    return y.transpose(0, 1).reshape(c, n).t()  # column-major rows, as one sample's transposed view


def masked_group_norm(norm: nn.GroupNorm, x: torch.Tensor, rows: PaddedRows) -> torch.Tensor:
    """``norm`` (a GroupNorm) of each sample of float32 ``x [S·R, C]`` with its mean and biased variance over the
    sample's real rows, as ``nn.GroupNorm`` computes them over an unpadded sample (``kernels/group_norm.py``: four
    launches). Inference only: no gradient flows through it (``ValueError`` where one is asked for)."""
    if torch.is_grad_enabled() and (x.requires_grad or (norm.affine and norm.weight.requires_grad)):
        raise ValueError("the padded GroupNorm is for inference: run the padded pass under torch.no_grad()")
    n, c = x.shape
    groups, per_sample = norm.num_groups, n // rows.samples
    size = c // groups
    y = torch.empty((n, c), dtype=torch.float32, device=x.device)
    sums = torch.zeros((rows.samples, groups, 2), dtype=torch.float64, device=x.device)
    stats = torch.empty((rows.samples, groups, 2), dtype=torch.float32, device=x.device)
    affine = [norm.weight, norm.bias] if norm.affine else [x.new_empty(0)] * 2
    count = rows.count.reshape(1)
    with _warp.scoped(x) as device:
        w_x, w_count, w_sums, w_stats = (_warp.to_warp(t) for t in (x.float(), count, sums, stats))
        wp.launch(K.group_sums, (rows.samples, -(-per_sample // K.CHUNK), c), device=device,
                  inputs=[w_x, w_count, per_sample, size, w_sums])
        wp.launch(K.group_stats, (rows.samples, groups), device=device,
                  inputs=[w_sums, w_count, size, float(norm.eps), w_stats])
        wp.launch(K.normalize, (n, c), device=device,
                  inputs=[w_x, w_stats, per_sample, size, *(_warp.to_warp(t.detach()) for t in affine),
                          _warp.to_warp(y)])
    return y


class Same(nn.Identity):
    """A block's missing unary (the channels already match): its input, whatever ``samples``."""

    def forward(self, x: torch.Tensor, samples: int | PaddedRows = 1) -> torch.Tensor:
        return x


class UnaryBlock(nn.Module):
    """Linear + norm (+ LeakyReLU 0.1)."""

    def __init__(self, in_channels: int, out_channels: int, activation: bool = True, norm: str | None = "group"):
        super().__init__()
        self.linear = nn.Linear(in_channels, out_channels, bias=False)
        self.norm = make_norm(norm, out_channels)
        self.activation = activation

    def forward(self, x: torch.Tensor, samples: int | PaddedRows = 1) -> torch.Tensor:
        x = apply_norm(self.norm, self.linear(x), samples)
        return nn.functional.leaky_relu(x, NEGATIVE_SLOPE) if self.activation else x


class KPConv(nn.Module):
    """Rigid KPConv layer: kernel points (a buffer, ``unit_kernel * radius``) and ``[K, C_in, C_out]`` weights;
    ``normalize`` as :func:`kdd_warp.ops.kpconv.kpconv`'s (the model's ``"positive"``: divided by the number of
    neighbours with a positive feature sum)."""

    def __init__(self, in_channels: int, out_channels: int, unit_kernel: torch.Tensor, radius: float, sigma: float,
                 normalize: str | None = "positive"):
        super().__init__()
        k = unit_kernel.shape[0]
        self.sigma, self.normalize = sigma, normalize
        self.register_buffer("kernel_points", unit_kernel.float() * radius)
        self.weights = nn.Parameter(torch.empty(k, in_channels, out_channels))
        nn.init.kaiming_uniform_(self.weights, a=math.sqrt(5))

    def forward(self, x, q_points, s_points, neighbors):
        return convolve(q_points, s_points, neighbors, x, self.kernel_points, self.weights, self.sigma,
                        self.normalize)


class KPConvBlock(nn.Module):
    """KPConv + norm + LeakyReLU 0.1."""

    def __init__(self, in_channels: int, out_channels: int, unit_kernel: torch.Tensor, radius: float, sigma: float,
                 norm: str | None = "group", normalize: str | None = "positive"):
        super().__init__()
        self.conv = KPConv(in_channels, out_channels, unit_kernel, radius, sigma, normalize)
        self.norm = make_norm(norm, out_channels)

    def forward(self, x, q_points, s_points, neighbors, samples: int | PaddedRows = 1):
        x = apply_norm(self.norm, self.conv(x, q_points, s_points, neighbors), samples)
        return nn.functional.leaky_relu(x, NEGATIVE_SLOPE)


def max_pool(x: torch.Tensor, neighbors: torch.Tensor) -> torch.Tensor:
    """Per query row, the channel-wise max over its neighbours' features (padding counts as 0)."""
    padded = torch.cat([x, x.new_zeros(1, x.shape[1])])
    return padded[neighbors].max(dim=1).values


def nearest_upsample(x: torch.Tensor, upsample: torch.Tensor) -> torch.Tensor:
    """Features of the nearest coarse point (``upsample [M, >=1]``, padding gives 0)."""
    padded = torch.cat([x, x.new_zeros(1, x.shape[1])])
    return padded[upsample[:, 0]]


class ResidualBlock(nn.Module):
    """Bottleneck residual block: unary (C_in -> C_out/4), KPConv block, unary (-> C_out, no activation),
    plus a shortcut (max-pooled over the pooling neighbours when strided, unary when C_in != C_out)."""

    def __init__(self, in_channels: int, out_channels: int, unit_kernel: torch.Tensor, radius: float, sigma: float,
                 strided: bool = False, norm: str | None = "group", normalize: str | None = "positive"):
        super().__init__()
        mid = max(1, out_channels // 4)
        self.strided = strided
        self.unary1 = UnaryBlock(in_channels, mid, norm=norm) if in_channels != mid else Same()
        self.conv = KPConvBlock(mid, mid, unit_kernel, radius, sigma, norm, normalize)
        self.unary2 = UnaryBlock(mid, out_channels, activation=False, norm=norm)
        self.shortcut = UnaryBlock(in_channels, out_channels, activation=False, norm=norm) \
            if in_channels != out_channels else Same()

    def forward(self, x, q_points, s_points, neighbors, samples: int | PaddedRows = 1,
                support_samples: int | PaddedRows | None = None):
        """``support_samples``: the support rows' (the input's), when they differ from the queries' (strided and
        padded)."""
        x_samples = samples if support_samples is None else support_samples
        y = self.unary2(self.conv(self.unary1(x, x_samples), q_points, s_points, neighbors, samples), samples)
        shortcut = self.shortcut(max_pool(x, neighbors) if self.strided else x, samples)
        return nn.functional.leaky_relu(y + shortcut, NEGATIVE_SLOPE)
