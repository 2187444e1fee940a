"""Rigid kernel point convolution (KPConv, linear influence) as a differentiable torch op.

``out_i = sum_m W_m^T sum_j h_ijm f_j`` with ``h_ijm = max(0, 1 - |(s_j - q_i) - k_m| / sigma)``. Warp computes
the kernel-point aggregates ``A [rows, K, C_in]`` chunk by chunk and torch multiplies them by the weights,
so peak memory is one chunk of ``A`` plus the inputs and outputs: neither the ``[M, H, K, 3]`` offsets nor
the ``[M, H, C_in]`` gathered features of the usual formulation are ever built. The backward pass
recomputes each chunk's aggregates instead of saving them; it is not itself differentiable (a double backward is
a ``RuntimeError``).
"""

from __future__ import annotations

import torch
import warp as wp
from torch.autograd.function import once_differentiable

from .. import _warp
from .._checks import (
    INDEX_LIMIT,
    check_points,
    check_positive,
    check_same_device,
    check_same_dtype,
    check_tensor,
    check_values,
)
from ..kernels import kpconv as K

NORMALIZE = (None, "valid", "positive")
CHUNK_ELEMENTS = 1 << 21  # aggregate entries per chunk on the CPU: 8 MiB in float32
CUDA_CHUNK_ELEMENTS = 1 << 24  # on CUDA: 64 MiB in float32, so a layer takes one or a few chunks (launches)
CHANNEL_DEVICES = ("cuda",)  # where a thread takes one channel (coalesced reads); the CPU's one thread takes all


def _chunks(m: int, k: int, c: int, h: int, device: torch.device) -> list[tuple[int, int]]:
    """Row ranges whose aggregates ``[rows, K, C]`` and influences ``[rows, H, K]`` fit the device's chunk budget."""
    budget = CUDA_CHUNK_ELEMENTS if device.type == "cuda" else CHUNK_ELEMENTS
    rows = max(1, budget // max(1, k * c, k * h))
    return [(r0, min(m, r0 + rows)) for r0 in range(0, m, rows)]


class _Views:
    """Launch arguments of the op's constant inputs and the launches shared by forward and backward (the concrete
    kernels of the inputs' scalar type)."""

    def __init__(self, q, s, neighbors, kernel_points, sigma: float, channels: int, device: str):
        vec = _warp.vec3_type(q.dtype)
        scalar = wp.float64 if q.dtype == torch.float64 else wp.float32
        self.kernels = K.OVERLOADS[scalar]
        self.q, self.s = _warp.to_arg(q, vec), _warp.to_arg(s, vec)
        self.neighbors = _warp.to_arg(neighbors)
        self.kernel_points = _warp.to_arg(kernel_points, vec)
        self.inv_sigma = scalar(1.0 / sigma)
        self.c_block = 1 if q.device.type in CHANNEL_DEVICES else max(1, channels)
        self.blocks = -(-channels // self.c_block)
        self.m_block = 1 if self.c_block == 1 else max(1, kernel_points.shape[0])  # kernel points a thread
        self.empty = s.shape[0] == 0 or neighbors.shape[1] == 0
        self.device, self.k, self.h = device, kernel_points.shape[0], neighbors.shape[1]
        self.channel = K.CHANNEL_KERNELS[scalar] if self.c_block == 1 and self.k <= K.POINT_CAPACITY else None

    def influence(self, r0: int, r1: int, like: torch.Tensor) -> tuple[torch.Tensor, object]:
        """The chunk's influences ``[rows, H, K]`` and their launch argument."""
        out = torch.empty((r1 - r0, self.h, self.k), dtype=like.dtype, device=like.device)
        arg = _warp.to_arg(out)
        m_blocks = -(-self.k // self.m_block)
        wp.launch(self.kernels.influence, (r1 - r0, self.h, m_blocks), device=self.device,
                  inputs=[self.q, self.s, self.neighbors, self.kernel_points, self.inv_sigma, r0, self.m_block, arg])
        return out, arg

    def aggregate(self, w_features, influence, r0: int, r1: int, like: torch.Tensor) -> torch.Tensor:
        shape = (r1 - r0, self.k, like.shape[1])
        if self.empty:
            return torch.zeros(shape, dtype=like.dtype, device=like.device)
        if self.channel is not None:  # it writes every entry
            agg = torch.empty(shape, dtype=like.dtype, device=like.device)
            wp.launch(self.channel.aggregate, (r1 - r0, self.blocks), device=self.device,
                      inputs=[self.neighbors, w_features, influence[1], r0, _warp.to_arg(agg)])
        else:
            agg = torch.zeros(shape, dtype=like.dtype, device=like.device)
            wp.launch(self.kernels.aggregate, (r1 - r0, self.blocks), device=self.device,
                      inputs=[self.neighbors, w_features, influence[1], r0, self.c_block, _warp.to_arg(agg)])
        return agg

    def scatter_features(self, w_grad_agg, influence, r0: int, r1: int, grad_features: torch.Tensor) -> None:
        """``grad_features`` += the chunk's adjoint of :meth:`aggregate`."""
        if self.channel is not None:
            wp.launch(self.channel.scatter_features, (r1 - r0, self.blocks), device=self.device,
                      inputs=[self.neighbors, w_grad_agg, influence[1], r0, _warp.to_arg(grad_features)])
        else:
            wp.launch(self.kernels.scatter_features, (r1 - r0, self.blocks), device=self.device,
                      inputs=[self.neighbors, w_grad_agg, influence[1], r0, self.c_block,
                              _warp.to_arg(grad_features)])


class _KPConv(torch.autograd.Function):
    @staticmethod
    def forward(ctx, q, s, neighbors, features, kernel_points, weights, sigma, scale):
        k, c_in, c_out = weights.shape
        m = q.shape[0]
        flat_w = weights.reshape(k * c_in, c_out)
        out = torch.zeros((m, c_out), dtype=features.dtype, device=features.device)
        with _warp.scoped(features) as device:
            views = _Views(q, s, neighbors, kernel_points, sigma, c_in, device)
            if not views.empty:
                w_features = _warp.to_arg(features)
                for r0, r1 in _chunks(m, k, c_in, views.h, features.device):
                    agg = views.aggregate(w_features, views.influence(r0, r1, features), r0, r1, features)
                    torch.mm(agg.view(r1 - r0, k * c_in), flat_w, out=out[r0:r1])
        if scale is not None:
            out *= scale[:, None]
        ctx.save_for_backward(q, s, neighbors, features, kernel_points, weights, scale)
        ctx.sigma = sigma
        return out

    @staticmethod
    @once_differentiable  # the backward's Warp launches are invisible to autograd: no double backward
    def backward(ctx, grad_out):
        q, s, neighbors, features, kernel_points, weights, scale = ctx.saved_tensors
        need_q, need_s, _, need_f, _, need_w = ctx.needs_input_grad[:6]
        k, c_in, c_out = weights.shape
        flat_w = weights.reshape(k * c_in, c_out)
        grad = grad_out * scale[:, None] if scale is not None else grad_out.contiguous()
        grad_w = torch.zeros_like(flat_w) if need_w else None
        grad_f = torch.zeros_like(features) if need_f else None
        need_points = need_q or need_s
        grad_q = torch.zeros_like(q) if need_points else None
        grad_s = torch.zeros_like(s) if need_points else None
        with _warp.scoped(features) as device:
            views = _Views(q, s, neighbors, kernel_points, ctx.sigma, c_in, device)
            if not views.empty:
                vec = _warp.vec3_type(q.dtype)
                w_features = _warp.to_arg(features)
                for r0, r1 in _chunks(q.shape[0], k, c_in, views.h, features.device):
                    g = grad[r0:r1]
                    influence = views.influence(r0, r1, features)
                    if need_w:
                        agg = views.aggregate(w_features, influence, r0, r1, features)
                        grad_w.addmm_(agg.view(r1 - r0, k * c_in).t(), g)
                    if not (need_f or need_points):
                        continue
                    grad_agg = torch.mm(g, flat_w.t()).view(r1 - r0, k, c_in)  # held: its launch argument is not
                    w_grad_agg = _warp.to_arg(grad_agg)
                    if need_f:
                        views.scatter_features(w_grad_agg, influence, r0, r1, grad_f)
                    if need_points:
                        wp.launch(views.kernels.scatter_points, r1 - r0, device=device,
                                  inputs=[views.q, views.s, views.neighbors, w_features, w_grad_agg,
                                          views.kernel_points, views.inv_sigma, r0,
                                          _warp.to_arg(grad_q, vec), _warp.to_arg(grad_s, vec)])
        grad_w = grad_w.view(k, c_in, c_out) if need_w else None
        return (grad_q if need_q else None, grad_s if need_s else None, None, grad_f, None, grad_w, None, None)


def neighbor_scale(
    neighbors: torch.Tensor, features: torch.Tensor, normalize: str | None, dtype: torch.dtype
) -> torch.Tensor | None:
    """Per query ``1 / count`` for ``normalize`` (``None``: no scaling); the count is at least 1."""
    if normalize is None:
        return None
    n = features.shape[0]
    if normalize == "valid":
        counts = (neighbors < n).sum(1)
    else:
        positive = torch.cat([features.sum(1) > 0, features.new_zeros(1, dtype=torch.bool)])
        counts = positive[neighbors].sum(1)
    return 1.0 / counts.clamp(min=1).to(dtype)


def convolve(
    q_points: torch.Tensor,
    s_points: torch.Tensor,
    neighbors: torch.Tensor,
    features: torch.Tensor,
    kernel_points: torch.Tensor,
    weights: torch.Tensor,
    sigma: float,
    normalize: str | None = None,
) -> torch.Tensor:
    """Unchecked core of :func:`kpconv` for internal hot paths (the model): contiguous inputs, one dtype."""
    scale = neighbor_scale(neighbors, features, normalize, features.dtype)
    return _KPConv.apply(q_points.contiguous(), s_points.contiguous(), neighbors.contiguous(),
                         features.contiguous(), kernel_points.contiguous(), weights.contiguous(), sigma, scale)


def _check_inputs(q_points, s_points, neighbors, features, kernel_points, weights, normalize) -> None:
    check_points("q_points", q_points, finite=False)
    check_points("s_points", s_points, finite=False)
    check_points("kernel_points", kernel_points, finite=False)
    check_tensor("neighbors", neighbors, (torch.int64,), ndim=2)
    check_tensor("features", features, ndim=2, finite=False)
    check_tensor("weights", weights, ndim=3, finite=False)
    check_same_device(q_points=q_points, s_points=s_points, neighbors=neighbors, features=features,
                      kernel_points=kernel_points, weights=weights)
    check_same_dtype(features=features, q_points=q_points, s_points=s_points, kernel_points=kernel_points,
                     weights=weights)
    m, n = q_points.shape[0], s_points.shape[0]
    if neighbors.shape[0] != m:
        raise ValueError(f"neighbors must have one row per query ({m}), got shape {tuple(neighbors.shape)}")
    if features.shape[0] != n:
        raise ValueError(f"features must have one row per support point ({n}), got shape {tuple(features.shape)}")
    if features.numel() > INDEX_LIMIT:
        raise ValueError(f"features has {features.numel()} entries, more than the index limit {INDEX_LIMIT}")
    if kernel_points.shape[0] == 0:
        raise ValueError("kernel_points must hold at least one point")
    if weights.shape[0] != kernel_points.shape[0] or weights.shape[1] != features.shape[1]:
        raise ValueError(
            f"weights must have shape [K={kernel_points.shape[0]}, C_in={features.shape[1]}, C_out], "
            f"got {tuple(weights.shape)}"
        )
    if normalize not in NORMALIZE:
        raise ValueError(f"normalize must be one of {NORMALIZE}, got {normalize!r}")
    in_range = () if not neighbors.numel() else (
        ((neighbors.min() >= 0) & (neighbors.max() <= n), f"neighbors must index s_points in [0, {n}] ({n} = padding)"),
    )
    check_values({"q_points": q_points, "s_points": s_points, "kernel_points": kernel_points, "features": features,
                  "weights": weights}, in_range)


def kpconv(
    q_points: torch.Tensor,
    s_points: torch.Tensor,
    neighbors: torch.Tensor,
    features: torch.Tensor,
    kernel_points: torch.Tensor,
    weights: torch.Tensor,
    sigma: float,
    normalize: str | None = None,
) -> torch.Tensor:
    """Rigid KPConv: ``out_i = sum_m W_m^T sum_j max(0, 1 - |(s_j - q_i) - k_m| / sigma) f_j``.

    Args:
        q_points: ``[M, 3]`` query points, float32/float64 on ``cpu`` or ``cuda``.
        s_points: ``[N, 3]`` support points.
        neighbors: ``[M, H]`` int64 rows of ``s_points`` per query, padded with ``N``.
        features: ``[N, C_in]`` support features.
        kernel_points: ``[K, 3]`` kernel point offsets (constants: no gradient).
        weights: ``[K, C_in, C_out]``.
        sigma: influence distance (> 0, a constant).
        normalize: ``None``; ``"valid"`` divides by each query's number of real neighbours; ``"positive"``
            by its number of neighbours whose feature sum is > 0 (the published KPConv/TCKDD code); both
            at least 1.

    All tensors share one device and one float dtype. Differentiable (first order) w.r.t. ``features``,
    ``weights``, ``q_points`` and ``s_points``; differentiating the gradients again is a ``RuntimeError``.

    Returns:
        ``[M, C_out]`` in the inputs' dtype, on their device.
    """
    _check_inputs(q_points, s_points, neighbors, features, kernel_points, weights, normalize)
    sigma = check_positive("sigma", sigma)
    return convolve(q_points, s_points, neighbors, features, kernel_points, weights, sigma, normalize)
