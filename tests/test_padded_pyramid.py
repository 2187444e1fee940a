"""The padded TCKDD pyramid (``models/padded.py``): the eager pyramid's values at fixed capacities with device
counts, whatever the padding rows of the input hold; outgrown capacities reported, never overrun."""

from __future__ import annotations

import pytest
import torch

from kdd_warp.models.padded import build_padded
from kdd_warp.models.pyramid import LEVELS, PRESETS, build_pyramid

FIELDS = ("points", "neighbors", "pools", "upsamples")


def lidar_like(n: int, seed: int, offset=(0.0, 0.0, 0.0)) -> torch.Tensor:
    """A ground plane, two walls and a dense pole (many points per voxel), ``offset`` away from the origin."""
    g = torch.Generator().manual_seed(seed)
    ground = torch.rand(n // 2, 3, generator=g) * torch.tensor([40.0, 40.0, 0.05])
    wall = torch.rand(n // 4, 3, generator=g) * torch.tensor([40.0, 0.1, 4.0])
    side = torch.rand(n // 8, 3, generator=g) * torch.tensor([0.1, 40.0, 4.0])
    pole = torch.rand(n - n // 2 - n // 4 - n // 8, 3, generator=g) * torch.tensor([0.05, 0.05, 3.0]) + 20.0
    return (torch.cat([ground, wall, side, pole]).double() + torch.tensor(offset, dtype=torch.float64)).float()


def padded_input(points: torch.Tensor, spare: int, fill: float, device: str):
    """The input buffer: ``points`` then ``spare`` rows of ``fill`` (which the build must ignore), and the count."""
    buffer = torch.cat([points, torch.full((spare, 3), fill)]).to(device)
    return buffer, torch.tensor([points.shape[0]], device=device)


@pytest.mark.parametrize(("offset", "fill", "headroom"), [((0.0, 0.0, 0.0), 0.0, 1.0),
                                                         ((-7.0, 3.0, 1.0), float("nan"), 1.125),
                                                         ((5e5, 5e6, 30.0), 1e30, 1.5)])
def test_padded_pyramid_equals_the_eager_pyramid_padded(device, offset, fill, headroom):
    """The padded build gives what ``build_pyramid(...).padded(capacities)`` gives, every table and point equal
    (the CPU: exactly; CUDA: the barycentres' float atomics sum in any order, so the tables are compared on the
    build's own level points), at capacities exactly the sizes or above them, at a far offset, with NaN or huge
    values in the input's padding rows."""
    preset = PRESETS["kitti"]
    points = lidar_like(5000, 1, offset)
    eager = build_pyramid(points.to(device), [points.shape[0]], preset)
    sizes = [p.shape[0] for p in eager.points]
    capacities = [max(2, int(headroom * s)) for s in sizes]
    buffer, count = padded_input(points, 123, fill, device)
    got = build_padded(buffer, count, preset, capacities)
    assert got.summary[:LEVELS].tolist() == sizes and got.pyramid.real.tolist() == sizes
    lo, hi = torch.aminmax(points.double(), dim=0)
    assert got.summary[LEVELS:].tolist() == torch.cat([lo, hi]).tolist()
    if device == "cpu":
        expected = eager.padded(capacities)
    else:
        for level, (p, q) in enumerate(zip(got.pyramid.points, eager.points, strict=True)):
            torch.testing.assert_close(p[:sizes[level]], q, atol=1e-4 * (1.0 + max(map(abs, offset))), rtol=0)
        levels = [p[:n] for p, n in zip(got.pyramid.points, sizes, strict=True)]
        expected = searched_again(eager, levels, preset).padded(capacities)
    for field in FIELDS:
        for level, (a, b) in enumerate(zip(getattr(got.pyramid, field), getattr(expected, field), strict=True)):
            assert a.shape == b.shape and torch.equal(a, b), (field, level)


def searched_again(pyramid, levels, preset):
    """``pyramid`` with ``levels`` as its points and its neighbour tables searched again eagerly on them (what the
    padded build's own level points give)."""
    from kdd_warp.models.pyramid import UPSAMPLE_REACH
    from kdd_warp.ops.neighbors import radius_search

    def search(q, s, radius, width):
        return radius_search(q, s, radius, width, [q.shape[0]], [s.shape[0]])[0]

    limits = preset.neighbor_limits
    pyramid.points = levels
    pyramid.neighbors = [search(levels[l], levels[l], preset.radius_at(l), limits[l]) for l in range(LEVELS)]
    pyramid.pools = [search(levels[l + 1], levels[l], preset.radius_at(l + 1), limits[l + 1])
                     for l in range(LEVELS - 1)]
    pyramid.upsamples = [search(levels[l], levels[l + 1], UPSAMPLE_REACH * preset.voxel_size * 2 ** (l + 1), 1)
                         for l in range(LEVELS - 1)]
    return pyramid


def test_outgrown_capacities_are_reported_not_overrun(device):
    """Levels larger than their capacities: the summary holds level 0's true size (the next levels subsample the
    rows that fit), the counts are clamped to the capacities, every index stays inside its support level (the build
    never writes or reads past a buffer)."""
    preset = PRESETS["kitti"]
    points = lidar_like(4000, 2).to(device)
    sizes = [p.shape[0] for p in build_pyramid(points, [points.shape[0]], preset).points]
    capacities = [max(2, s // 3) for s in sizes]
    buffer, count = padded_input(points.cpu(), 0, 0.0, device)
    got = build_padded(buffer, count, preset, capacities)
    found = got.summary[:LEVELS].long()
    assert found[0] == sizes[0] and (found.cpu() > torch.tensor(capacities)).all()
    assert got.pyramid.real.tolist() == capacities
    for level, table in enumerate(got.pyramid.neighbors):
        assert table.min() >= 0 and table.max() <= capacities[level]
    for level, (pools, ups) in enumerate(zip(got.pyramid.pools, got.pyramid.upsamples, strict=True)):
        assert pools.max() <= capacities[level] and ups.max() <= capacities[level + 1]


def test_graphed_description_checks_the_input(device):
    """The graphed description's one read checks what the eager pyramid checks: NaN/inf and too small a cloud are
    ``ValueError`` (after the replay: the build itself never faults on them), and a good cloud still works after."""
    from kdd_warp.models.tckdd import TCKDD

    torch.manual_seed(0)  # the learned weights come from torch's global generator: not from the tests run before
    model = TCKDD("kitti", width=0.0625, seed=5).eval().to(device)
    graphed = model.graphed(1)
    good = lidar_like(3000, 3).to(device)
    with torch.no_grad():
        first = graphed(good)
        sized = (graphed.input_capacity, list(graphed.capacities), graphed.captures)
        bad = good.clone()
        bad[17, 1] = float("nan")
        with pytest.raises(ValueError, match="NaN or inf"):
            graphed(bad)
        with pytest.raises(ValueError, match="at least 2"):
            graphed(torch.rand(40, 3, device=device))
        again = graphed(good)
    assert (graphed.input_capacity, graphed.capacities, graphed.captures) == sized  # both fit: no new graph
    for a, b in zip(first, again, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
