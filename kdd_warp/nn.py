"""KPConv layers as ``torch.nn.Module`` s: the TCKDD network's convolution and blocks, checked at the boundary.

Every layer takes a cloud or a stacked batch of clouds::

    layer(points [N, 3], features [N, C_in], lengths=None, neighbors=None, queries=None, query_lengths=None)
        -> [M, C_out]

``points`` are the supports (float32/float64, any device the layer is on), ``lengths`` an optional ``[B]`` int
tensor (or list) splitting a stacked batch, ``queries`` the output points (default ``points``; a strided
:class:`ResidualBlock` needs the coarser cloud here) with ``query_lengths`` (default ``lengths``). ``neighbors``
``[M, H]`` int64 rows of ``points`` per query padded with ``N`` (the :func:`kdd_warp.radius_neighbors` convention)
are searched within the layer's ``radius`` (``max_neighbors`` per row, the nearest first) when not given: pass
:meth:`neighbors`' table to reuse it across layers and steps. The output carries a gradient to ``features``, to
the layer's parameters and to ``points`` and ``queries`` (the neighbour indices are constants).

Coordinates are taken relative to each support cloud's first point before the cast to the layer's dtype, so
float64 points far from the origin lose no precision. ``norm`` (:data:`NORMS`): ``"group"`` (GroupNorm over all
rows of the batch as one sample, as TCKDD), ``"batch"``, ``"layer"`` or ``None``. ``normalize``: the KPConv sum
divided by each query's number of real neighbours (``"valid"``, the default), of neighbours with a positive feature
sum (``"positive"``, the published KPConv and TCKDD), or not (``None``).
"""

from __future__ import annotations

import torch

from . import _warp
from ._checks import check_bool, check_int, check_lengths, check_points, check_positive, check_tensor, offsets
from .models import blocks
from .models.blocks import NORMS
from .models.kernel_points import MAX_KERNEL_SIZE, kernel_points
from .ops.kpconv import NORMALIZE
from .ops.neighbors import radius_neighbors

__all__ = ["NORMS", "KPConv", "KPConvBlock", "ResidualBlock", "UnaryBlock", "kernel_points"]

SIGMA_RATIO = 2.0 / 3.0  # default sigma / radius (TCKDD's KITTI preset: 0.6 / 0.9)


def _layer_config(in_channels, out_channels, radius, sigma, kernel_size, max_neighbors, norm, normalize,
                  seed) -> dict:
    """The checked constructor arguments of a KPConv layer, with the unit kernel and the resolved sigma."""
    check_int("in_channels", in_channels, low=1)
    check_int("out_channels", out_channels, low=1)
    radius = check_positive("radius", radius)
    sigma = SIGMA_RATIO * radius if sigma is None else check_positive("sigma", sigma)
    if norm not in NORMS:
        raise ValueError(f"norm must be one of {NORMS}, got {norm!r}")
    if normalize not in NORMALIZE:
        raise ValueError(f"normalize must be one of {NORMALIZE}, got {normalize!r}")
    kernel_size = check_int("kernel_size", kernel_size, 1, MAX_KERNEL_SIZE)
    return {"unit_kernel": kernel_points(kernel_size, 1.0, check_int("seed", seed, 0, 2**63 - 1)),
            "radius": radius, "sigma": sigma, "max_neighbors": check_positive("max_neighbors", max_neighbors, True)}


def _local(points: torch.Tensor, lengths: list[int], origins: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``points`` minus their cloud's origin (``origins [B, 3]``), in ``dtype``; differentiable."""
    counts = _warp.to_device(lengths, torch.int64, points.device)
    return (points - origins.to(points.dtype).repeat_interleave(counts, dim=0, output_size=points.shape[0])).to(dtype)


class _PointLayer:
    """What the public layers share: the boundary checks, the neighbour search and the ``forward`` signature.
    Mixed in before a :mod:`kdd_warp.models.blocks` module, whose unchecked ``forward`` it calls."""

    in_channels: int
    radius: float
    max_neighbors: int
    strided: bool = False
    queries_iff_strided = False  # a residual block's shortcut is pooled onto the queries only when strided

    def _keep(self, in_channels: int, out_channels: int, config: dict) -> None:
        self.in_channels, self.out_channels = in_channels, out_channels
        self.radius, self.max_neighbors = config["radius"], config["max_neighbors"]

    def neighbors(self, points: torch.Tensor, lengths=None, queries: torch.Tensor | None = None,
                  query_lengths=None) -> torch.Tensor:
        """``[M, max_neighbors]`` int64 rows of ``points`` within ``radius`` of each query (``queries``, default
        ``points``), padded with ``N``: the table ``forward`` searches when given none."""
        queries = points if queries is None else queries
        query_lengths = lengths if query_lengths is None else query_lengths
        return radius_neighbors(queries, points, self.radius, self.max_neighbors, query_lengths=query_lengths,
                                support_lengths=lengths)

    def _inputs(self, points, features, lengths, neighbors, queries, query_lengths):
        """``(features, queries, supports, neighbors)`` checked, coordinates local and in the layer's dtype."""
        parameter = next(self.parameters())
        check_points("points", points)
        check_tensor("features", features, ndim=2)
        for name, t in (("points", points), ("features", features)):
            if t.device != parameter.device:
                raise ValueError(f"{name} is on {t.device} but the layer is on {parameter.device}: move one of them")
        if features.dtype != parameter.dtype:
            raise TypeError(f"features is {str(features.dtype).removeprefix('torch.')} but the layer's parameters "
                            f"are {str(parameter.dtype).removeprefix('torch.')}: convert one of them")
        n = points.shape[0]
        if features.shape != (n, self.in_channels):
            raise ValueError(f"features must have shape [N={n}, in_channels={self.in_channels}], "
                             f"got {tuple(features.shape)}")
        if self.strided and queries is None:
            raise ValueError("a strided block needs queries: the coarser points its output is on")
        if queries is not None and not self.strided and self.queries_iff_strided:
            raise ValueError("queries given to a ResidualBlock that is not strided (strided=True pools onto them)")
        s_len = check_lengths("lengths", lengths, n, points.device)
        if queries is None:
            if query_lengths is not None:
                raise ValueError("query_lengths given without queries")
            queries, q_len = points, s_len
        else:
            check_points("queries", queries)
            if queries.device != points.device:
                raise ValueError(f"queries is on {queries.device} but points is on {points.device}")
            if query_lengths is None and len(s_len) > 1:
                raise ValueError("query_lengths is needed with queries when lengths splits a batch")
            q_len = check_lengths("query_lengths", query_lengths, queries.shape[0], points.device)
            if len(q_len) != len(s_len):
                raise ValueError(f"query_lengths has {len(q_len)} clouds but lengths has {len(s_len)}")
        if neighbors is None:
            neighbors = self.neighbors(points, s_len, None if queries is points else queries, q_len)
        else:
            self._check_neighbors(neighbors, queries.shape[0], n, points.device)
        starts = _warp.to_device(offsets(s_len)[:-1], torch.int64, points.device).clamp(max=max(n - 1, 0))
        origins = points.detach()[starts] if n else points.new_zeros(len(s_len), 3)
        supports = _local(points, s_len, origins, parameter.dtype)
        local_queries = supports if queries is points else _local(queries, q_len, origins, parameter.dtype)
        return features, local_queries, supports, neighbors

    @staticmethod
    def _check_neighbors(neighbors, m: int, n: int, device: torch.device) -> None:
        check_tensor("neighbors", neighbors, (torch.int64,), ndim=2)
        if neighbors.device != device:
            raise ValueError(f"neighbors is on {neighbors.device} but points is on {device}")
        if neighbors.shape[0] != m:
            raise ValueError(f"neighbors must have one row per query ({m}), got shape {tuple(neighbors.shape)}")
        if neighbors.numel() and (int(neighbors.min()) < 0 or int(neighbors.max()) > n):
            raise ValueError(f"neighbors must index points in [0, {n}] ({n} = padding)")

    def forward(self, points: torch.Tensor, features: torch.Tensor, lengths=None, neighbors: torch.Tensor | None = None,
                queries: torch.Tensor | None = None, query_lengths=None) -> torch.Tensor:
        """``[M, out_channels]`` features on the queries (see the module docstring)."""
        return super().forward(*self._inputs(points, features, lengths, neighbors, queries, query_lengths))


class KPConv(_PointLayer, blocks.KPConv):
    """Rigid KPConv (linear influence): ``out_i = sum_m W_m^T sum_j max(0, 1 - |(p_j - q_i) - k_m| / sigma) f_j``
    over the neighbours ``j`` of query ``i`` within ``radius``, optionally divided by their count (``normalize``).

    Args:
        in_channels, out_channels: feature widths.
        radius: neighbourhood radius (m); the kernel points lie at ``0.66 * radius`` from the centre on average.
        sigma: kernel point influence distance (default ``2/3 * radius``).
        kernel_size: kernel points, row 0 the centre (:func:`kernel_points`, seeded by ``seed``).
        max_neighbors: neighbours kept per query when the layer searches them (the nearest).
        normalize: ``"valid"``, ``"positive"`` or ``None`` (module docstring).

    The ``kernel_points`` buffer (``[K, 3]``) and the ``weights`` parameter (``[K, C_in, C_out]``) are the state.
    """

    def __init__(self, in_channels: int, out_channels: int, radius: float, sigma: float | None = None, *,
                 kernel_size: int = 15, max_neighbors: int = 32, normalize: str | None = "valid", seed: int = 0):
        c = _layer_config(in_channels, out_channels, radius, sigma, kernel_size, max_neighbors, None, normalize, seed)
        super().__init__(in_channels, out_channels, c["unit_kernel"], c["radius"], c["sigma"], normalize)
        self._keep(in_channels, out_channels, c)


class KPConvBlock(_PointLayer, blocks.KPConvBlock):
    """:class:`KPConv` + ``norm`` + LeakyReLU(0.1); arguments as :class:`KPConv`'s, ``norm`` one of :data:`NORMS`."""

    def __init__(self, in_channels: int, out_channels: int, radius: float, sigma: float | None = None, *,
                 kernel_size: int = 15, max_neighbors: int = 32, norm: str | None = "group",
                 normalize: str | None = "valid", seed: int = 0):
        c = _layer_config(in_channels, out_channels, radius, sigma, kernel_size, max_neighbors, norm, normalize, seed)
        super().__init__(in_channels, out_channels, c["unit_kernel"], c["radius"], c["sigma"], norm, normalize)
        self._keep(in_channels, out_channels, c)


class ResidualBlock(_PointLayer, blocks.ResidualBlock):
    """Bottleneck residual block of KPConv networks: unary ``C_in -> C_out/4``, :class:`KPConvBlock`, unary
    ``-> C_out`` without activation, plus a shortcut, then LeakyReLU(0.1). ``strided=True`` puts the output on
    ``queries`` (a coarser cloud, e.g. a :func:`kdd_warp.grid_subsample` of ``points``) and max-pools the shortcut
    over each query's neighbours. Other arguments as :class:`KPConvBlock`'s."""

    queries_iff_strided = True

    def __init__(self, in_channels: int, out_channels: int, radius: float, sigma: float | None = None, *,
                 strided: bool = False, kernel_size: int = 15, max_neighbors: int = 32, norm: str | None = "group",
                 normalize: str | None = "valid", seed: int = 0):
        c = _layer_config(in_channels, out_channels, radius, sigma, kernel_size, max_neighbors, norm, normalize, seed)
        super().__init__(in_channels, out_channels, c["unit_kernel"], c["radius"], c["sigma"],
                         check_bool("strided", strided), norm, normalize)
        self._keep(in_channels, out_channels, c)


class UnaryBlock(blocks.UnaryBlock):
    """Linear (no bias) + ``norm`` + LeakyReLU(0.1) (``activation=False``: none) on ``[N, in_channels]`` features."""

    def __init__(self, in_channels: int, out_channels: int, activation: bool = True, norm: str | None = "group"):
        check_int("in_channels", in_channels, low=1)
        check_int("out_channels", out_channels, low=1)
        if norm not in NORMS:
            raise ValueError(f"norm must be one of {NORMS}, got {norm!r}")
        super().__init__(in_channels, out_channels, activation, norm)
        self.in_channels, self.out_channels = in_channels, out_channels

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        check_tensor("features", features, ndim=2)
        if features.shape[1] != self.in_channels:
            raise ValueError(f"features must have shape [N, in_channels={self.in_channels}], "
                             f"got {tuple(features.shape)}")
        if features.device != self.linear.weight.device or features.dtype != self.linear.weight.dtype:
            raise ValueError(f"features is {features.dtype} on {features.device} but the layer is "
                             f"{self.linear.weight.dtype} on {self.linear.weight.device}: convert one of them")
        return super().forward(features)

