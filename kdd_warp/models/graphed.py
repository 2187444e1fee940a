"""TCKDD's evaluation description of one cloud replayed as one CUDA graph: the pyramid (~300 launches and 8 host
reads built eagerly) and the network (~600 launches) become one replay and one read.

A graph's shapes are fixed and a sweep's size changes, so the cloud is copied into an input buffer with its count
on the device and the pyramid built at per-level capacities (:mod:`.padded`) that only grow (an eighth over the
level that outgrew them). The one read after the replay brings the true level sizes and the input's bounds: the
bounds are checked as the eager pyramid checks them, and a sweep whose level outgrew its capacity grows the
capacities, captures again and replays. GroupNorm takes its statistics over the real rows
(:class:`~.blocks.PaddedRows`), padding rows have no neighbours and are nobody's neighbour, so the real rows get what
an unpadded pass gives them, up to float32 summation order. Warp's launches run on torch's stream
(``_warp.scoped``) and join torch's capture there.

On the CPU (no graphs) the same padded pass runs eagerly: what the tests check there is the padding.
"""

from __future__ import annotations

import math
import warnings

import torch
import warp as wp

from .. import _warp
from ..ops.subsample import check_extent
from .padded import build_padded
from .pyramid import LEVELS, build_pyramid, turn_matrices

HEADROOM = 1.125  # a grown capacity: this much over the level that outgrew it
ALIGN = 256  # capacities are multiples of this


def capacity(size: int) -> int:
    """The padded rows for a level of ``size`` points: ``HEADROOM`` over it, rounded up to ``ALIGN``."""
    return max(ALIGN, ALIGN * math.ceil(HEADROOM * size / ALIGN))


class GraphedNetwork:
    """``model``'s evaluation description of one cloud averaged over ``rotations`` turns (``model.forward_averaged``;
    one turn: ``forward_pyramid``), pyramid included, at padded capacities, replayed as a CUDA graph on CUDA. Call
    it with ``points [N, 3]`` (N > 0, float, on the model's device; checked by the caller except for finiteness and
    extent, checked here); it returns ``(level-0 points [N0, 3], descriptors [N0, D], saliency [N0])``, fresh
    tensors, and raises ``ValueError`` for a non-finite cloud or one whose pyramid has a level of fewer than 2
    points."""

    def __init__(self, model: torch.nn.Module, rotations: int):
        self.model, self.rotations = model, rotations
        self.capacities = [0] * LEVELS
        self.input_capacity = 0
        self.captures = 0  # graphs captured so far (one per growth)
        self._points: torch.Tensor | None = None  # the static input buffer and its count
        self._count: _warp.Staged | None = None
        self._turns: torch.Tensor | None = None  # made outside the capture (a copy to the device cannot be captured)
        self._outputs: tuple[torch.Tensor, ...] | None = None  # level 0, descriptors, saliency, summary
        self._graph: torch.cuda.CUDAGraph | None = None

    def __call__(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        n = points.shape[0]
        if self._points is None:  # the first cloud sizes the levels from its eager pyramid
            self._grow(n, [p.shape[0] for p in build_pyramid(points, [n], self.model.preset).points])
        elif n > self.input_capacity:  # the levels are sized by their own overflow (a cloud's level sizes follow
            self._grow(n, self.capacities)  # its extent and density, not its point count)
        while True:
            self._points[:n].copy_(points)
            self._count.write(n)
            if self._graph is None:
                self._outputs = self._forward()
            else:
                self._graph.replay()
            level0, descriptors, saliency, summary = self._outputs
            values = summary.tolist()  # the one host read
            check_extent(values[LEVELS:], self.model.preset.voxel_size, 1)  # finite, in range, keyed
            sizes = [int(v) for v in values[:LEVELS]]
            if all(s <= c for s, c in zip(sizes, self.capacities, strict=True)):
                break
            self._grow(n, sizes)
        if min(sizes) < 2:
            level = sizes.index(min(sizes))
            raise ValueError(f"points: {n} points give {sizes[level]} at level {level} of TCKDD's pyramid (voxel "
                             f"{self.model.preset.voxel_size * 2**level:g} m); every level needs at least 2 (its "
                             f"GroupNorm cannot normalise one): give a larger cloud")
        return level0[:sizes[0]].clone(), descriptors[:sizes[0]].clone(), saliency[:sizes[0]].clone()

    def _grow(self, n: int, sizes: list[int]) -> None:
        """New static buffers for an input of ``n`` points and levels of ``sizes``, each capacity kept where it holds
        its level, and a new graph."""
        self.input_capacity = max(self.input_capacity, capacity(n))
        self.capacities = [c if s <= c else capacity(s) for s, c in zip(sizes, self.capacities, strict=True)]
        device = self.model.descriptor_head.weight.device
        self._points = torch.zeros((self.input_capacity, 3), dtype=torch.float32, device=device)
        self._count = _warp.Staged((1,), torch.int64, device)
        self._turns = turn_matrices(self.rotations, device)
        self._graph = self._capture() if device.type == "cuda" else None

    def _forward(self) -> tuple[torch.Tensor, ...]:
        padded = build_padded(self._points, self._count.tensor, self.model.preset, self.capacities)
        pyramid = padded.pyramid
        if self.rotations == 1:
            descriptors, saliency = self.model.forward_pyramid(pyramid)
        else:
            turned = pyramid.turned(self.rotations, self._turns)
            descriptors, saliency = self.model.forward_turned(turned, self.rotations)
        return pyramid.points[0], descriptors, saliency, padded.summary

    def _capture(self) -> torch.cuda.CUDAGraph | None:
        """The description of the static input, run once on a side stream (modules load, the allocator warms) and
        captured; its outputs stay in the graph's pool. None (and a warning; the pass then runs eagerly) when the
        capture fails."""
        stream = torch.cuda.Stream(self._points.device)
        stream.wait_stream(torch.cuda.current_stream())
        graph = torch.cuda.CUDAGraph()
        # Warp's current stream is the capture stream before the capture starts, so the Warp launches inside switch
        # no stream (a switch makes the new stream wait on an event of the old one: not in a capture)
        with torch.no_grad(), wp.ScopedStream(wp.stream_from_torch(stream)):
            with torch.cuda.stream(stream):
                self._forward()
            torch.cuda.current_stream().wait_stream(stream)
            try:
                with torch.cuda.graph(graph, stream=stream, capture_error_mode="thread_local"):
                    self._outputs = self._forward()
            except RuntimeError as err:
                warnings.warn(f"TCKDD's CUDA graph capture failed ({err}); its forward runs eagerly", stacklevel=3)
                return None
        self.captures += 1
        return graph
