"""TCKDD's evaluation forward replayed as one CUDA graph: the network's ~600 launches a sweep become one.

A graph's shapes are fixed and the pyramid's level sizes change from sweep to sweep, so the pyramid is padded
(:meth:`~.pyramid.Pyramid.padded`) to per-level capacities that only grow (an eighth over the level that outgrew
them), copied into the graph's static inputs and the graph replayed. GroupNorm takes its statistics over the real
rows (:class:`~.blocks.PaddedRows`), padding rows have no neighbours and are nobody's neighbour, so the real rows
get what an unpadded pass gives them, up to float32 summation order. A sweep that outgrows a capacity captures
again. Warp's KPConv launches run on torch's stream (``_warp.scoped``) and join torch's capture there.

On the CPU (no graphs) the same padded pass runs eagerly: what the tests check there is the padding.
"""

from __future__ import annotations

import math
import warnings

import torch
import warp as wp

from .pyramid import LEVELS, Pyramid

HEADROOM = 1.125  # a grown capacity: this much over the level that outgrew it
ALIGN = 256  # capacities are multiples of this


def capacity(size: int) -> int:
    """The padded rows for a level of ``size`` points: ``HEADROOM`` over it, rounded up to ``ALIGN``."""
    return max(ALIGN, ALIGN * math.ceil(HEADROOM * size / ALIGN))


def _tensors(pyramid: Pyramid) -> list[torch.Tensor]:
    return [*pyramid.points, *pyramid.neighbors, *pyramid.pools, *pyramid.upsamples, pyramid.real]


class GraphedNetwork:
    """``model``'s evaluation forward averaged over ``rotations`` turns (``model.forward_averaged``; one turn:
    ``forward_pyramid``) of one-cloud pyramids, at padded capacities, replayed as a CUDA graph on CUDA. Call it
    with a pyramid; it returns ``(descriptors [N0, D], saliency [N0])``, fresh tensors."""

    def __init__(self, model: torch.nn.Module, rotations: int):
        self.model, self.rotations = model, rotations
        self.capacities = [0] * LEVELS
        self.captures = 0  # graphs captured so far (one per growth)
        self._inputs: Pyramid | None = None
        self._outputs: tuple[torch.Tensor, torch.Tensor] | None = None
        self._graph: torch.cuda.CUDAGraph | None = None

    def __call__(self, pyramid: Pyramid) -> tuple[torch.Tensor, torch.Tensor]:
        sizes = [p.shape[0] for p in pyramid.points]
        grown = [c if n <= c else capacity(n) for n, c in zip(sizes, self.capacities, strict=True)]
        staged = pyramid.padded(grown)
        if self.rotations > 1:
            staged = staged.turned(self.rotations)
        if grown != self.capacities or self._inputs is None:  # new static inputs (these), a new graph
            self.capacities, self._inputs = grown, staged
            self._graph = self._capture() if pyramid.points[0].is_cuda else None
        else:
            for target, source in zip(_tensors(self._inputs), _tensors(staged), strict=True):
                target.copy_(source)
        if self._graph is None:
            descriptors, saliency = self._forward()
        else:
            self._graph.replay()
            descriptors, saliency = self._outputs
        return descriptors[:sizes[0]].clone(), saliency[:sizes[0]].clone()

    def _forward(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self.rotations == 1:
            return self.model.forward_pyramid(self._inputs)
        return self.model.forward_turned(self._inputs, self.rotations)

    def _capture(self) -> torch.cuda.CUDAGraph | None:
        """The forward over the static inputs, run once on a side stream (modules load, the allocator warms) and
        captured; its outputs stay in the graph's pool. None (and a warning; the pass then runs eagerly) when the
        capture fails."""
        stream = torch.cuda.Stream(self._inputs.points[0].device)
        stream.wait_stream(torch.cuda.current_stream())
        graph = torch.cuda.CUDAGraph()
        # Warp's current stream is the capture stream before the capture starts, so the Warp launches inside switch
        # no stream (a switch makes the new stream wait on an event of the old one: not in a capture)
        with wp.ScopedStream(wp.stream_from_torch(stream)):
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
