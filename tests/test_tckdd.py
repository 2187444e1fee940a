"""TCKDD blocks, pyramid and model: shapes, invariants, brute-force neighbour checks, save/load."""

from __future__ import annotations

import dataclasses
import math
import os

import pytest
import torch

from kdd_warp.models.blocks import PaddedRows, ResidualBlock, group_count, masked_group_norm, max_pool, nearest_upsample
from kdd_warp.models.kernel_points import kernel_points
from kdd_warp.models.pyramid import PRESETS, build_pyramid
from kdd_warp.models.tckdd import TCKDD


def scene(n=1500, seed=0, extent=(12.0, 12.0, 2.0)) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, generator=g) * torch.tensor(extent)


@pytest.mark.parametrize(("channels", "groups"), [(64, 32), (2048, 32), (48, 24), (12, 12), (34, 17), (7, 7), (1, 1)])
def test_group_count(channels, groups):
    assert group_count(channels) == groups


@pytest.mark.parametrize("affine", [True, False])
def test_masked_group_norm_equals_group_norm_of_the_real_rows(device, affine):
    """The padded GroupNorm gives each sample's real rows what ``nn.GroupNorm`` (float64) gives the unpadded sample,
    whatever the padding holds (large values, a far offset); padding rows come out finite; it refuses gradients."""
    gen = torch.Generator().manual_seed(3)
    samples, rows, real, channels = 3, 700, 517, 48
    x = torch.randn(samples * rows, channels, generator=gen) * 2.0 + 5.0
    x.view(samples, rows, channels)[:, real:] = 1e4 * torch.randn(samples, rows - real, channels, generator=gen)
    norm = torch.nn.GroupNorm(group_count(channels), channels, affine=affine)
    if affine:
        with torch.no_grad():
            norm.weight.copy_(torch.rand(channels, generator=gen) + 0.5)
            norm.bias.copy_(torch.randn(channels, generator=gen))
    reference = norm.double()
    expected = [reference(x.view(samples, rows, channels)[s, :real].double().t()[None])[0].t() for s in range(samples)]
    norm = norm.float().to(device)
    with torch.no_grad():
        got = masked_group_norm(norm, x.to(device), PaddedRows(samples, torch.tensor([real], device=device)[0]))
    assert got.shape == x.shape and got.dtype == torch.float32 and torch.isfinite(got).all()
    for s in range(samples):
        torch.testing.assert_close(got.view(samples, rows, channels)[s, :real].cpu().double(), expected[s],
                                   atol=2e-5, rtol=1e-5)
    if affine:
        with pytest.raises(ValueError, match="inference"):
            masked_group_norm(norm, x.to(device), PaddedRows(samples, torch.tensor(real, device=device)))


def test_max_pool_and_upsample():
    x = torch.tensor([[1.0, -2.0], [3.0, -1.0], [-5.0, -4.0]])
    neighbors = torch.tensor([[0, 1, 1], [2, 3, 3], [3, 3, 3]])  # padding counts as 0
    assert torch.equal(max_pool(x, neighbors), torch.tensor([[3.0, -1.0], [0.0, 0.0], [0.0, 0.0]]))
    assert torch.equal(nearest_upsample(x, torch.tensor([[2], [0], [3]])), torch.tensor([[-5.0, -4.0], [1.0, -2.0],
                                                                                         [0.0, 0.0]]))


def test_residual_block_shapes_and_gradients(device):
    pts = scene(300).to(device)
    pyramid = build_pyramid(pts, [300], PRESETS["kitti"])
    unit = kernel_points(15)
    block = ResidualBlock(8, 16, unit, 1.8, 1.2, strided=True).to(device)
    x = torch.randn(pyramid.points[0].shape[0], 8, device=device, requires_grad=True)
    y = block(x, pyramid.points[1], pyramid.points[0], pyramid.pools[0])
    assert y.shape == (pyramid.points[1].shape[0], 16)
    y.square().sum().backward()
    assert x.grad.abs().sum() > 0 and all(p.grad is not None for p in block.parameters())


def test_pyramid_levels_and_neighbours(device):
    a, b = scene(800, 1), scene(600, 2) + 100.0
    pts = torch.cat([a, b]).to(device)
    preset = PRESETS["kitti"]
    pyramid = build_pyramid(pts, [800, 600], preset)
    sizes = [p.shape[0] for p in pyramid.points]
    assert all(s1 < s0 for s0, s1 in zip(sizes, sizes[1:], strict=False))
    for level, (p, lens) in enumerate(zip(pyramid.points, pyramid.lengths, strict=True)):
        assert p.device.type == torch.device(device).type and sum(lens) == p.shape[0] and len(lens) == 2
        assert pyramid.neighbors[level].shape == (p.shape[0], preset.neighbor_limits[level])
    for level in range(4):
        fine, coarse = pyramid.points[level].cpu().double(), pyramid.points[level + 1].cpu().double()
        pools = pyramid.pools[level].cpu()
        d = torch.cdist(coarse, fine)
        # every pooling neighbour is within the next level's radius; rows not truncated hold all of them
        r = preset.radius_at(level + 1)
        valid = pools < fine.shape[0]
        rows = torch.arange(coarse.shape[0])[:, None].expand_as(pools)
        assert torch.all(d[rows[valid], pools[valid]] <= r * (1 + 1e-5))
        full = valid.sum(1) < pools.shape[1]
        counts = valid.sum(1)[full]
        assert torch.all(counts >= (d[full] <= r * (1 - 1e-5)).sum(1))
        assert torch.all(counts <= (d[full] <= r * (1 + 1e-5)).sum(1))
        # neighbours never cross clouds
        cloud_fine = torch.arange(fine.shape[0]) >= pyramid.lengths[level][0]
        cloud_coarse = torch.arange(coarse.shape[0]) >= pyramid.lengths[level + 1][0]
        assert torch.all(cloud_fine[pools[valid]] == cloud_coarse[rows[valid]])
        up = pyramid.upsamples[level].cpu()[:, 0]
        assert torch.all(up < coarse.shape[0])  # always found: within the coarse voxel's diagonal
        assert torch.all(cloud_coarse[up] == cloud_fine)
        assert torch.allclose(d.t()[torch.arange(fine.shape[0]), up], d.min(0).values)


@pytest.mark.parametrize("width", [0.0625, 0.1])
def test_model_outputs(device, width):
    model = TCKDD("kitti", width=width).to(device)
    pts = torch.cat([scene(1200, 3), scene(900, 4)]).to(device)
    lengths = torch.tensor([1200, 900], device=device)
    p0, desc, sal, len0 = model(pts, lengths)
    n0 = p0.shape[0]
    assert desc.shape == (n0, 32) and sal.shape == (n0,) and int(len0.sum()) == n0 and len0.device == p0.device
    assert torch.allclose(desc.norm(dim=1), torch.ones(n0, device=device), atol=1e-5)
    assert torch.all(sal > 0) and torch.isfinite(sal).all()
    (desc[:, 0].sum() + sal.sum()).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
    p0b, desc_b, sal_b = model(pts[:1200])
    assert p0b.shape[0] == int(len0[0])


def test_model_cuda_matches_cpu():
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    model = TCKDD("3dmatch", width=0.0625)
    pts = scene(1500, 5, (1.0, 1.0, 0.5))
    _, d_cpu, s_cpu = model(pts)
    _, d_gpu, s_gpu = model.cuda()(pts.cuda())
    torch.testing.assert_close(d_gpu.cpu(), d_cpu, rtol=1e-3, atol=1e-3)
    torch.testing.assert_close(s_gpu.cpu(), s_cpu, rtol=1e-3, atol=1e-3)


def test_rotation_averaging_is_invariant_to_its_turns():
    model = TCKDD("kitti", width=0.0625).eval()
    pts = scene(1500, 7) - torch.tensor([6.0, 6.0, 1.0])
    quarter = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])

    def described(rotations, cloud):
        model.rotations = rotations
        with torch.no_grad():
            return model(cloud)

    p0, d1, s1 = described(1, pts)
    q0, e1, _ = described(1, pts @ quarter.T)
    order = torch.cdist(q0 @ quarter, p0).argmin(0)  # the same level-0 points, turned back
    torch.testing.assert_close((q0 @ quarter)[order], p0, atol=1e-5, rtol=0)
    assert (d1 * e1[order]).sum(1).mean() < 0.99  # one pass is not invariant
    _, d4, s4 = described(4, pts)
    _, e4, t4 = described(4, pts @ quarter.T)
    torch.testing.assert_close(e4[order], d4, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(t4[order], s4, atol=1e-4, rtol=1e-4)
    assert torch.allclose(d4.norm(dim=1), torch.ones(d4.shape[0]), atol=1e-5)
    model.train()  # training always takes one pass
    _, d_train, _ = model(pts)
    torch.testing.assert_close(d_train, d1)
    with pytest.raises(ValueError, match="rotations"):
        model.rotations = 0
    for bad in (2.0, True, "2"):
        with pytest.raises(TypeError, match="rotations"):
            model.rotations = bad


def test_stacked_turns_equal_separate_passes(device):
    """The R turns in one stacked pass (``Pyramid.turned``, GroupNorm per copy) give what R separate passes over the
    turned pyramid give, averaged in the same order."""
    model = TCKDD("kitti", width=0.0625, seed=3).eval().to(device)
    pyramid = model.pyramid((scene(2000, 9) - torch.tensor([6.0, 6.0, 1.0])).to(device))
    rotations = 3
    stacked = pyramid.turned(rotations)
    sizes = [p.shape[0] for p in pyramid.points]
    assert [p.shape[0] for p in stacked.points] == [rotations * n for n in sizes]
    for level, n in enumerate(sizes):  # copy r indexes its own rows; padding is the stacked support count
        rows = stacked.neighbors[level].view(rotations, n, -1)
        padded = pyramid.neighbors[level] == n
        for r in range(rotations):
            assert torch.equal(rows[r], torch.where(padded, rotations * n, pyramid.neighbors[level] + r * n))
    total_d, total_s = 0.0, 0.0
    with torch.no_grad():
        for r in range(rotations):
            a = 2 * math.pi * r / rotations
            turn_t = torch.tensor([[math.cos(a), math.sin(a), 0.0], [-math.sin(a), math.cos(a), 0.0],
                                   [0.0, 0.0, 1.0]], device=device)
            d, s = model.forward_pyramid(dataclasses.replace(pyramid, points=[p @ turn_t for p in pyramid.points]))
            total_d, total_s = total_d + d, total_s + s
        d_stacked, s_stacked = model.forward_averaged(pyramid, rotations)
    d_separate, s_separate = torch.nn.functional.normalize(total_d, dim=1), total_s / rotations
    tolerance = 1e-6 if device == "cpu" else 1e-5  # CPU: the same GEMMs; a vectorised softplus may round apart
    torch.testing.assert_close(d_stacked, d_separate, atol=tolerance, rtol=tolerance)
    torch.testing.assert_close(s_stacked, s_separate, atol=tolerance, rtol=tolerance)


@pytest.mark.parametrize("rotations", [1, 3])
def test_padded_pyramid_gives_the_unpadded_outputs(device, rotations):
    """A pyramid padded to larger level sizes (padding rows without neighbours, GroupNorm over the real rows) gives
    its real rows the unpadded pass's descriptors and saliency, one turn or several stacked; the padding rows stay
    finite."""
    torch.manual_seed(0)  # the learned weights come from torch's global generator: not from the tests run before
    model = TCKDD("kitti", width=0.0625, seed=4).eval().to(device)
    pyramid = model.pyramid((scene(2500, 11) - torch.tensor([6.0, 6.0, 1.0])).to(device))
    sizes = [p.shape[0] for p in pyramid.points]
    padded = pyramid.padded([n + 7 * (level + 1) + 40 for level, n in enumerate(sizes)])
    assert padded.real.tolist() == sizes and [p.shape[0] for p in padded.points] == [
        n + 7 * (level + 1) + 40 for level, n in enumerate(sizes)]
    for level, n in enumerate(sizes):  # padding rows: no neighbours; real rows: the same ones, padded apart
        capacity = padded.points[level].shape[0]
        assert (padded.neighbors[level][n:] == capacity).all()
        assert torch.equal(padded.neighbors[level][:n], torch.where(pyramid.neighbors[level] == n, capacity,
                                                                    pyramid.neighbors[level]))
    with torch.no_grad():
        expected = model.forward_averaged(pyramid, rotations) if rotations > 1 else model.forward_pyramid(pyramid)
        got = model.forward_averaged(padded, rotations) if rotations > 1 else model.forward_pyramid(padded)
    assert all(torch.isfinite(t).all() for t in got)
    for a, b in zip(got, expected, strict=True):
        torch.testing.assert_close(a[:sizes[0]], b, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("rotations", [1, 3])
def test_graphed_network_follows_changing_sweeps(device, rotations):
    """GraphedNetwork over clouds of changing size: capacities grow only when the input or a level outgrows them (a
    capture each time on CUDA, the replay otherwise) and every cloud gets the eager pyramid's level-0 points and
    pass's outputs; ``describe`` takes it on CUDA."""
    from kdd_warp.models import tckdd
    from kdd_warp.models.graphed import GraphedNetwork

    torch.manual_seed(0)  # the learned weights come from torch's global generator: not from the tests run before
    model = TCKDD("kitti", width=0.0625, seed=5).eval().to(device)
    graphed = GraphedNetwork(model, rotations)
    growths, previous = 0, None
    for n, seed in ((2500, 1), (2000, 2), (4000, 3), (2600, 4), (4100, 5)):
        points = (scene(n, seed, (16.0, 16.0, 2.0)) - torch.tensor([8.0, 8.0, 1.0])).to(device)
        pyramid = model.pyramid(points)
        with torch.no_grad():
            expected = (model.forward_averaged(pyramid, rotations) if rotations > 1
                        else model.forward_pyramid(pyramid))
            level0, *got = graphed(points)
        state = [graphed.input_capacity, *graphed.capacities]
        growths += state != previous
        previous = state
        assert all(c >= p.shape[0] for c, p in zip(graphed.capacities, pyramid.points, strict=True))
        torch.testing.assert_close(level0, pyramid.points[0], atol=1e-5, rtol=0)
        for a, b in zip(got, expected, strict=True):
            assert a.shape == b.shape
            torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    assert 2 <= growths <= 3
    if device == "cpu":
        assert graphed.captures == 0
    else:  # a cloud that outgrows the input and then a level captures twice
        assert growths <= graphed.captures <= 2 * growths
    cloud = (scene(3000, 6) - torch.tensor([6.0, 6.0, 1.0])).to(device)
    replayed = model.describe(cloud, rotations)
    saved = tckdd.CUDA_GRAPHS
    tckdd.CUDA_GRAPHS = False
    try:
        eager = model.describe(cloud, rotations)
    finally:
        tckdd.CUDA_GRAPHS = saved
    for a, b in zip(replayed, eager, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    assert (rotations in model.__dict__.get("_graphs", {})) == (device != "cpu")


def test_save_load(tmp_path):
    torch.manual_seed(0)  # the learned weights' initial values come from torch's global generator
    model = TCKDD("3dmatch", width=0.0625, seed=2, rotations=3)
    pts = scene(1000, 6, (1.0, 1.0, 0.5))
    _, desc, sal = model(pts)
    model.save(tmp_path / "full.pt")
    model.save(tmp_path / "half.pt", half=True)
    loaded = TCKDD.load(tmp_path / "full.pt")
    assert loaded.config == model.config and loaded.rotations == 3
    _, desc2, sal2 = loaded(pts)
    assert torch.equal(desc, desc2) and torch.equal(sal, sal2)
    half = TCKDD.load(tmp_path / "half.pt")
    assert all(v.dtype == torch.float32 for v in half.state_dict().values() if v.is_floating_point())
    _, desc3, _ = half(pts)
    assert (desc3 * desc).sum(1).mean() > 0.99
    torch.save({"state_dict": {}}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="TCKDD"):
        TCKDD.load(tmp_path / "bad.pt")


def test_load_cached_once_per_file_and_device(tmp_path):
    """``load_cached`` loads a checkpoint once per process and device (a rewritten file is loaded again);
    ``describe`` equals the evaluation-mode forward at any rotation count and leaves the shared model unchanged."""
    from kdd_warp.models.tckdd import load_cached

    torch.manual_seed(0)
    path = tmp_path / "m.pt"
    TCKDD("3dmatch", width=0.0625, seed=2, rotations=2).save(path)
    first = load_cached(path)
    assert load_cached(str(path), torch.device("cpu")) is first and not first.training
    assert not any(p.requires_grad for p in first.parameters())
    pts = scene(400, 7, (1.0, 1.0, 0.5))
    reference = TCKDD.load(path).eval()
    for rotations in (1, 2):
        reference.rotations = rotations
        with torch.no_grad():
            expected = reference(pts)
        got = first.describe(pts, rotations)
        assert all(torch.equal(a, b) for a, b in zip(expected, got, strict=True))
    assert first.rotations == 2 and reference.rotations == 2  # describe never sets it
    TCKDD("3dmatch", width=0.0625, seed=5).save(path)
    os.utime(path, ns=(1, 1))  # a new modification time even on a coarse clock
    assert load_cached(path) is not first


def test_bad_inputs_and_empty():
    model = TCKDD(width=0.0625)
    bad = scene(100)
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="points"):
        model(bad)
    with pytest.raises(ValueError, match="lengths"):
        model(scene(100), torch.tensor([50, 40]))
    with pytest.raises(ValueError, match="preset"):
        TCKDD("nuscenes")
    p0, desc, sal = model(torch.zeros(0, 3))
    assert p0.shape == (0, 3) and desc.shape == (0, 32) and sal.shape == (0,)
    for tiny in (torch.zeros(1, 3), torch.rand(5, 3)):  # one point at the coarsest level: named, not torch's error
        for call in (model, model.eval().describe):
            with pytest.raises(ValueError, match=r"points: \d+ points give 1 at level \d of TCKDD's pyramid"):
                call(tiny)
        model.train()
