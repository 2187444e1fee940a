"""TCKDD: the KPConv encoder-decoder of KDD-LOAM that outputs, per level-0 point, a 32-d L2-normalised
descriptor and a saliency uncertainty ``sigma > 0`` (lower = more salient).

Encoder (widths for ``width = 1``): level 0 KPConv 1->64 and a residual block 64->128; levels 1-4 a
strided residual block (max-pool shortcut) and two residual blocks doubling the width, up to 2048.
Decoder: nearest upsampling, concatenation with the encoder skip, a unary block, down to level 0 (128).
Heads: linear -> 32 then L2 normalisation; unary -> linear -> softplus + ``SIGMA_FLOOR``.

KPConv's kernel points have a fixed orientation, so the network is only as invariant to rotations about z as
its training made it. In evaluation mode, ``rotations = R > 1`` averages it over the rotations by
``2·pi·r / R`` (frame averaging): the pyramid is built once, its points are turned about z ``R`` times with
the same neighbourhoods, and the descriptors (re-normalised) and uncertainties are averaged.
"""

from __future__ import annotations

import functools
import os
import pickle
import zipfile
from pathlib import Path
from typing import NamedTuple

import torch
from torch import nn

from .. import _warp
from .._checks import check_device, check_int, check_lengths, check_memory, check_points, check_positive
from .blocks import KPConvBlock, PaddedRows, ResidualBlock, UnaryBlock, nearest_upsample
from .graphed import GraphedNetwork
from .kernel_points import MAX_KERNEL_SIZE, kernel_points
from .pyramid import LEVELS, PRESETS, Pyramid, build_pyramid, get_preset

WEIGHTS = Path(__file__).parent / "weights"  # the checkpoints the package ships
SIGMA_FLOOR = 1e-3
CUDA_GRAPHS = True  # describe() on CUDA replays the network as a graph (models/graphed.py)
FORMAT = "kdd_warp.tckdd/1"


def shipped_weights(preset: str) -> Path:
    """Where the package keeps its TCKDD weights for a preset (``"kitti"``, ``"3dmatch"``), shipped or not."""
    return WEIGHTS / f"tckdd_{preset}.pt"


def checkpoint_path(weights: str | Path) -> Path:
    """A checkpoint path; a bare file name (``"tckdd_kitti.pt"``) names a file in :data:`WEIGHTS`."""
    if not isinstance(weights, (str, Path)):
        raise TypeError(f"weights must be a path (str or Path), got {type(weights).__name__}")
    path = Path(weights)
    return WEIGHTS / path if path.parent == Path() else path


class Description(NamedTuple):
    """A cloud described: its level-0 ``points [N0, 3]``, their ``descriptors [N0, D]`` and ``saliency``
    uncertainty ``[N0]`` (lower = more salient)."""

    points: torch.Tensor
    descriptors: torch.Tensor
    saliency: torch.Tensor


class BatchDescription(NamedTuple):
    """A stacked batch described: :class:`Description`'s fields and ``lengths [B]`` int64 of level 0."""

    points: torch.Tensor
    descriptors: torch.Tensor
    saliency: torch.Tensor
    lengths: torch.Tensor


def check_config(preset, width, descriptor_dim, kernel_size, seed) -> dict:
    """A TCKDD config's types and ranges (``TypeError``/``ValueError``), as the dict :class:`TCKDD` keeps."""
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    return {"preset": preset, "width": check_positive("width", width),
            "descriptor_dim": check_int("descriptor_dim", descriptor_dim, low=1),
            "kernel_size": check_int("kernel_size", kernel_size, 1, MAX_KERNEL_SIZE),
            "seed": check_int("seed", seed, 0, 2**63 - 1)}


def model_bytes(config: dict) -> int:
    """Bytes of the float32 parameters and buffers that ``config`` builds, counted on the meta device (nothing is
    allocated)."""
    probe = nn.Module.__new__(TCKDD)
    nn.Module.__init__(probe)
    with torch.device("meta"):
        TCKDD._build(probe, config, generate_kernel=False)
    return 4 * sum(t.numel() for t in (*probe.parameters(), *probe.buffers()))


class TCKDD(nn.Module):
    """TCKDD network. ``preset``: ``"kitti"`` (LiDAR) or ``"3dmatch"`` (RGB-D); ``width`` scales every
    channel count (first width ``round(64 * width)``, at least 4); ``kernel_size`` in ``[1, 256]``; the
    parameters may take at most ``MEMORY_LIMIT`` (2 GiB, ``width`` up to about 4.7), checked before anything is
    allocated; ``rotations``: z-rotations averaged over in evaluation mode (an int >= 1; 1 = none; saved with the
    weights, settable on a loaded model)."""

    def __init__(self, preset: str = "kitti", width: float = 1.0, descriptor_dim: int = 32, kernel_size: int = 15,
                 seed: int = 0, generate_kernel: bool = True, rotations: int = 1):
        super().__init__()
        config = check_config(preset, width, descriptor_dim, kernel_size, seed)
        check_memory("its parameters", model_bytes(config), f"TCKDD config {config}")
        self._build(config, generate_kernel)
        self.rotations = rotations

    def _build(self, config: dict, generate_kernel: bool) -> None:
        """The layers of a checked ``config`` (on torch's default device)."""
        preset, width, descriptor_dim, kernel_size, seed = (config[k] for k in (
            "preset", "width", "descriptor_dim", "kernel_size", "seed"))
        self.config = dict(config)
        self.preset = get_preset(preset)
        unit = kernel_points(kernel_size, 1.0, seed) if generate_kernel else torch.zeros(kernel_size, 3)
        base = max(4, round(64 * width))
        widths = [2 * base * 2**level for level in range(LEVELS)]

        def conv_args(level):
            return unit, self.preset.radius_at(level), self.preset.sigma_at(level)

        self.encoder = nn.ModuleList([nn.ModuleList([KPConvBlock(1, base, *conv_args(0)),
                                                     ResidualBlock(base, widths[0], *conv_args(0))])])
        for level in range(1, LEVELS):
            c = widths[level - 1]
            self.encoder.append(nn.ModuleList([
                ResidualBlock(c, c, *conv_args(level), strided=True),
                ResidualBlock(c, 2 * c, *conv_args(level)),
                ResidualBlock(2 * c, 2 * c, *conv_args(level)),
            ]))
        self.decoder = nn.ModuleList([UnaryBlock(widths[level + 1] + widths[level], widths[level])
                                      for level in range(LEVELS - 1)])
        self.descriptor_head = nn.Linear(widths[0], descriptor_dim)
        self.saliency_head = nn.Sequential(UnaryBlock(widths[0], widths[0] // 2), nn.Linear(widths[0] // 2, 1))

    def forward_pyramid(self, pyramid: Pyramid, samples: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
        """``(descriptors [N0, D], saliency [N0])`` on the pyramid's level-0 points; ``samples`` equal copies of one
        cloud stacked (:meth:`~.pyramid.Pyramid.turned`) are normalised apart, over their real rows in a
        :meth:`~.pyramid.Pyramid.padded` pyramid (no host read: a replayed graph runs it)."""
        p = pyramid.points
        rows = [samples] * LEVELS
        if pyramid.real is not None:
            rows = [PaddedRows(samples, pyramid.real[level]) for level in range(LEVELS)]
        x = torch.ones(p[0].shape[0], 1, device=p[0].device)
        skips = []
        for level, blocks in enumerate(self.encoder):
            for i, block in enumerate(blocks):
                if level > 0 and i == 0:
                    x = block(x, p[level], p[level - 1], pyramid.pools[level - 1], rows[level], rows[level - 1])
                else:
                    x = block(x, p[level], p[level], pyramid.neighbors[level], rows[level])
            skips.append(x)
        for level in range(LEVELS - 2, -1, -1):
            x = self.decoder[level](torch.cat([nearest_upsample(x, pyramid.upsamples[level]), skips[level]], 1),
                                    rows[level])
        descriptors = nn.functional.normalize(self.descriptor_head(x), dim=1)
        unary, linear = self.saliency_head
        saliency = nn.functional.softplus(linear(unary(x, rows[0]))[:, 0]) + SIGMA_FLOOR
        return descriptors, saliency

    @property
    def rotations(self) -> int:
        return self.config["rotations"]

    @rotations.setter
    def rotations(self, value: int) -> None:
        self.config["rotations"] = check_int("rotations", value, low=1)

    def forward_averaged(self, pyramid: Pyramid, rotations: int) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`forward_pyramid` averaged over ``rotations`` evenly spaced turns of the pyramid about z, the turns
        stacked into one pass."""
        return self.forward_turned(pyramid.turned(rotations), rotations)

    def forward_turned(self, turned: Pyramid, rotations: int) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`forward_averaged` of a pyramid already :meth:`~.pyramid.Pyramid.turned` ``rotations`` times."""
        descriptors, saliency = self.forward_pyramid(turned, samples=rotations)
        n = turned.points[0].shape[0] // rotations
        descriptors, saliency = descriptors.view(rotations, n, -1), saliency.view(rotations, n)
        mean_descriptor, mean_saliency = descriptors[0], saliency[0]
        for r in range(1, rotations):  # turn by turn, in order: the sum of separate passes
            mean_descriptor, mean_saliency = mean_descriptor + descriptors[r], mean_saliency + saliency[r]
        return nn.functional.normalize(mean_descriptor, dim=1), mean_saliency / rotations

    def _check_input(self, points: torch.Tensor) -> None:
        check_points("points", points, finite=False)  # the level-0 subsample reads the bounds: it checks them
        device = self.descriptor_head.weight.device
        if points.device != device:
            raise ValueError(f"points is on {points.device} but the model is on {device}: move one of them")

    def pyramid(self, points: torch.Tensor, lengths: torch.Tensor | None = None) -> Pyramid:
        """Checked pyramid construction for ``points [N, 3]`` (a stacked batch with ``lengths``). A non-empty input
        whose pyramid has a level of fewer than 2 points (a cloud smaller than the coarsest voxel) is a
        ``ValueError``: the network's GroupNorm cannot normalise one point."""
        self._check_input(points)
        pyramid = build_pyramid(points, check_lengths("lengths", lengths, points.shape[0], points.device),
                                self.preset)
        sizes = [p.shape[0] for p in pyramid.points]
        if sizes[0] and min(sizes) < 2:
            level = sizes.index(min(sizes))
            raise ValueError(f"points: {points.shape[0]} points give {sizes[level]} at level {level} of TCKDD's "
                             f"pyramid (voxel {self.preset.voxel_size * 2**level:g} m); every level needs at least "
                             f"2 (its GroupNorm cannot normalise one): give a larger cloud")
        return pyramid

    def forward(self, points: torch.Tensor, lengths: torch.Tensor | None = None):
        """Describe a cloud or a stacked batch.

        Args:
            points: ``[N, 3]`` float32/float64 on the model's device (``cpu`` or ``cuda``).
            lengths: optional ``[B]`` int tensor splitting a stacked batch (e.g. the two scans of a pair).

        Returns:
            :class:`Description` ``(points [N0, 3] float32, descriptors [N0, 32] float32, saliency [N0] float32)``
            on the level-0 points; with ``lengths`` a :class:`BatchDescription` (also ``lengths [B]`` int64). In
            evaluation mode with ``rotations > 1``, averaged over that many turns about z (:meth:`forward_averaged`).
        """
        pyramid = self.pyramid(points, lengths)
        if self.training or self.rotations == 1:
            descriptors, saliency = self.forward_pyramid(pyramid)
        else:
            descriptors, saliency = self.forward_averaged(pyramid, self.rotations)
        if lengths is None:
            return Description(pyramid.points[0], descriptors, saliency)
        lengths_l0 = _warp.to_device(pyramid.lengths[0], torch.int64, points.device)
        return BatchDescription(pyramid.points[0], descriptors, saliency, lengths_l0)

    @torch.no_grad()
    def describe(self, points: torch.Tensor, rotations: int | None = None):
        """Evaluation-mode :meth:`forward` of one cloud averaged over ``rotations`` turns (default: the model's),
        without gradients and without changing the model (safe on a shared :func:`load_cached` model): a
        :class:`Description`. On CUDA (with :data:`CUDA_GRAPHS`) the pyramid and the network run as one replayed
        graph at padded level sizes (:mod:`.graphed`), the same outputs up to float32 rounding."""
        rotations = self.rotations if rotations is None else rotations
        if CUDA_GRAPHS and points.is_cuda and points.shape[0]:
            self._check_input(points)
            return Description(*self.graphed(rotations)(points))
        pyramid = self.pyramid(points)
        if rotations == 1:
            descriptors, saliency = self.forward_pyramid(pyramid)
        else:
            descriptors, saliency = self.forward_averaged(pyramid, rotations)
        return Description(pyramid.points[0], descriptors, saliency)

    def graphed(self, rotations: int) -> GraphedNetwork:
        """This model's :class:`~.graphed.GraphedNetwork` of ``rotations`` turns (made once, kept with the model)."""
        graphs = self.__dict__.setdefault("_graphs", {})
        if rotations not in graphs:
            graphs[rotations] = GraphedNetwork(self, rotations)
        return graphs[rotations]

    def save(self, path: str | Path, half: bool = False) -> None:
        """``torch.save`` of the config and state (learned float tensors as fp16 with ``half``)."""
        state = {k: v.half() if half and v.is_floating_point() and k.split(".")[-1] != "kernel_points" else v
                 for k, v in self.state_dict().items()}
        torch.save({"format": FORMAT, "config": self.config, "state_dict": state}, path)

    @classmethod
    def load(cls, path: str | Path, map_location: str | torch.device = "cpu") -> TCKDD:
        """A model saved by :meth:`save`; kernel points come from the file, never regenerated.

        ``FileNotFoundError`` when ``path`` does not exist; ``ValueError`` naming it when it is not such a file
        (not a torch file, another format, a config out of range or too large, weights that do not fit it)."""
        map_location = check_device("map_location", map_location)
        if not isinstance(path, (str, os.PathLike)):
            raise TypeError(f"path must be a str or os.PathLike, got {type(path).__name__}")
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"TCKDD checkpoint {path} does not exist")
        try:
            blob = torch.load(path, map_location=map_location, weights_only=True)
        except (pickle.UnpicklingError, zipfile.BadZipFile, RuntimeError, EOFError, ValueError) as err:
            raise ValueError(f"{path} is not a TCKDD checkpoint (torch.load: {err})") from None
        if not isinstance(blob, dict) or blob.get("format") != FORMAT:
            raise ValueError(f"{path} is not a TCKDD file saved by TCKDD.save")
        try:
            model = cls(**blob["config"], generate_kernel=False)
            reference = model.state_dict()
            model.load_state_dict({k: v.to(reference[k].dtype) for k, v in blob["state_dict"].items()})
        except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as err:
            raise ValueError(f"{path} holds an invalid TCKDD checkpoint: {err}") from None
        return model.to(map_location)


def load_cached(path: str | Path, device: str | torch.device = "cpu") -> TCKDD:
    """The checkpoint ``path`` as a frozen evaluation-mode model on ``device``, loaded once per process: one model
    per (file, size, modification time, device), the four most recent kept. Shared between callers: run it with
    :meth:`TCKDD.forward_pyramid` / :meth:`TCKDD.forward_averaged` rather than setting its ``rotations``."""
    resolved = Path(path).resolve()
    stat = resolved.stat()
    return _load_frozen(str(resolved), stat.st_size, stat.st_mtime_ns, str(check_device("device", device)))


@functools.lru_cache(maxsize=4)
def _load_frozen(path: str, size: int, mtime_ns: int, device: str) -> TCKDD:
    del size, mtime_ns  # cache key only: a rewritten file is loaded again
    return TCKDD.load(path, map_location=device).eval().requires_grad_(False)
