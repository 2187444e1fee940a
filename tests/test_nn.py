"""kdd_warp.nn: the public KPConv layers against the torch gather formulation and brute-force neighbours (float64),
batches, gradients, origins, norms and every boundary error."""

from __future__ import annotations

import pytest
import torch
from kpconv_reference import kpconv_reference
from neighbor_reference import radius_reference

import kdd_warp
from kdd_warp import nn as knn
from kdd_warp.models import blocks


def cloud(n: int, seed: int, device: str, extent: float = 4.0, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 3, generator=g, dtype=torch.float64) * extent).to(device=device, dtype=dtype)


def reference_conv(layer: knn.KPConv, points, features, queries=None, q_len=None, s_len=None) -> torch.Tensor:
    """The layer's output from brute-force neighbours and the gather formulation, in float64."""
    queries = points if queries is None else queries
    idx, _, _ = radius_reference(queries.detach().cpu().double().numpy(), points.detach().cpu().double().numpy(),
                                 layer.radius, layer.max_neighbors, q_len, s_len)
    return kpconv_reference(queries.double(), points.double(), torch.from_numpy(idx).to(points.device),
                            features.double(),
                            layer.kernel_points.double(), layer.weights.double(), layer.sigma, layer.normalize)


@pytest.mark.parametrize("normalize", ["valid", "positive", None])
def test_kpconv_matches_reference(device, normalize):
    torch.manual_seed(0)
    layer = knn.KPConv(3, 5, radius=0.8, max_neighbors=64, normalize=normalize).to(device)
    points = cloud(400, 1, device, dtype=torch.float32)
    features = torch.randn(400, 3, device=device)
    out = layer(points, features)
    assert out.shape == (400, 5) and out.dtype == torch.float32 and out.device.type == torch.device(device).type
    torch.testing.assert_close(out.double(), reference_conv(layer, points, features), rtol=1e-4, atol=1e-5)


def test_kpconv_batch_queries_and_given_neighbors(device):
    """A stacked batch never mixes clouds; queries (a subsample) get the rows the reference gives them; a given
    neighbour table gives what the layer searches itself."""
    torch.manual_seed(1)
    layer = knn.KPConv(2, 4, radius=1.0, max_neighbors=48).to(device)
    a, b = cloud(300, 2, device, dtype=torch.float32), cloud(200, 3, device, dtype=torch.float32)
    points = torch.cat([a, b])
    lengths = torch.tensor([300, 200], device=device)
    features = torch.randn(500, 2, device=device)
    queries, q_lengths, _ = kdd_warp.grid_subsample(points, 1.0, lengths)
    out = layer(points, features, lengths, queries=queries, query_lengths=q_lengths)
    ref = reference_conv(layer, points, features, queries, q_lengths.tolist(), lengths.tolist())
    torch.testing.assert_close(out.double(), ref, rtol=1e-4, atol=1e-5)
    first = layer(a, features[:300], queries=queries[: int(q_lengths[0])])
    torch.testing.assert_close(out[: int(q_lengths[0])], first, rtol=1e-5, atol=1e-6)
    table = layer.neighbors(points, lengths, queries, q_lengths)
    assert table.shape == (queries.shape[0], 48) and int(table.max()) <= 500
    given = layer(points, features, lengths, neighbors=table, queries=queries, query_lengths=q_lengths)
    torch.testing.assert_close(given, out)


def test_gradients_match_reference(device):
    """Gradients to features, weights, points and queries agree with the gather formulation's autograd."""
    torch.manual_seed(2)
    layer = knn.KPConv(2, 3, radius=0.9, max_neighbors=64).to(device).double()
    points = cloud(150, 4, device).requires_grad_()
    features = torch.randn(150, 2, device=device, dtype=torch.float64, requires_grad=True)
    queries = cloud(60, 5, device).requires_grad_()
    layer(points, features, queries=queries).square().sum().backward()
    got = [t.grad.clone() for t in (points, features, queries, layer.weights)]
    for t in (points, features, queries, layer.weights):
        t.grad = None
    reference_conv(layer, points, features, queries).square().sum().backward()
    for g, t in zip(got, (points, features, queries, layer.weights), strict=True):
        torch.testing.assert_close(g, t.grad, rtol=1e-9, atol=1e-9)
        assert bool(t.grad.abs().sum() > 0)


@pytest.mark.parametrize("offset", [0.0, 5e6])
def test_far_origin_float64_points(device, offset):
    """float64 points 5e6 m away give a float32 layer the answer it gives near the origin."""
    torch.manual_seed(3)
    layer = knn.KPConvBlock(1, 8, radius=0.7).to(device)
    points = cloud(300, 6, device)
    features = torch.ones(300, 1, device=device)
    near = layer(points, features)
    far = layer(points + torch.tensor([offset, -offset, 0.5 * offset], device=device, dtype=torch.float64), features)
    torch.testing.assert_close(far, near, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("norm", ["group", "batch", "layer", None])
def test_blocks_equal_the_model_blocks(device, norm):
    """Each public block computes what the network's unchecked block computes with the same weights."""
    torch.manual_seed(4)
    points = cloud(400, 7, device, dtype=torch.float32)
    coarse = kdd_warp.grid_subsample(points, 0.8).points
    public = knn.ResidualBlock(8, 16, 0.8, strided=True, norm=norm, max_neighbors=40).to(device)
    internal = blocks.ResidualBlock(8, 16, knn.kernel_points(15, 1.0, 0), 0.8, public.conv.conv.sigma,
                                    strided=True, norm=norm, normalize="valid").to(device)
    internal.load_state_dict(public.state_dict())
    features = torch.randn(400, 8, device=device)
    pools = public.neighbors(points, queries=coarse)
    out = public(points, features, queries=coarse)
    assert out.shape == (coarse.shape[0], 16)
    torch.testing.assert_close(out, internal(features, coarse - points[:1], points - points[:1], pools),
                               rtol=1e-5, atol=1e-5)
    unary = knn.UnaryBlock(16, 4, norm=norm).to(device)
    assert unary(out).shape == (coarse.shape[0], 4)


def test_empty_cloud(device):
    layer = knn.ResidualBlock(4, 8, 1.0).to(device)
    out = layer(torch.zeros(0, 3, device=device), torch.zeros(0, 4, device=device))
    assert out.shape == (0, 8)


def test_kernel_points_exported():
    assert kdd_warp.kernel_points is knn.kernel_points
    kp = knn.kernel_points(15, radius=2.0)
    assert kp.shape == (15, 3) and torch.all(kp[0] == 0)
    layer = knn.KPConv(1, 1, radius=2.0)
    torch.testing.assert_close(layer.kernel_points, knn.kernel_points(15, 1.0) * 2.0)


@pytest.mark.parametrize("kwargs, error, match", [
    ({"radius": -1.0}, ValueError, "radius"),
    ({"radius": "1"}, TypeError, "radius"),
    ({"sigma": 0.0}, ValueError, "sigma"),
    ({"kernel_size": 0}, ValueError, "kernel_size"),
    ({"max_neighbors": 0}, ValueError, "max_neighbors"),
    ({"norm": "instance"}, ValueError, "norm"),
    ({"normalize": "mean"}, ValueError, "normalize"),
    ({"in_channels": 0}, ValueError, "in_channels"),
    ({"strided": "yes"}, TypeError, "strided"),
])
def test_constructor_errors(kwargs, error, match):
    args = {"in_channels": 2, "out_channels": 4, "radius": 1.0, **kwargs}
    with pytest.raises(error, match=match):
        knn.ResidualBlock(**args)


def test_forward_errors():
    layer = knn.KPConv(2, 4, radius=1.0)
    points, features = torch.rand(10, 3), torch.rand(10, 2)
    cases = [
        (lambda: layer(points, torch.rand(10, 3)), ValueError, "in_channels=2"),
        (lambda: layer(points, torch.rand(9, 2)), ValueError, r"N=10"),
        (lambda: layer(points[:, :2], features), ValueError, "points"),
        (lambda: layer(points, features.double()), TypeError, "features is float64"),
        (lambda: layer(points, features, lengths=[4, 4]), ValueError, "lengths sums to 8"),
        (lambda: layer(points, features, neighbors=torch.full((10, 4), 11)), ValueError, "neighbors must index"),
        (lambda: layer(points, features, neighbors=torch.zeros(9, 4, dtype=torch.int64)), ValueError, "one row"),
        (lambda: layer(points, features, neighbors=torch.zeros(10, 4, dtype=torch.int32)), TypeError, "neighbors"),
        (lambda: layer(points, features, query_lengths=[10]), ValueError, "without queries"),
        (lambda: layer(points, features, [5, 5], queries=points), ValueError, "query_lengths is needed"),
        (lambda: layer(torch.full((10, 3), float("nan")), features), ValueError, "NaN"),
        (lambda: knn.ResidualBlock(2, 4, 1.0, strided=True)(points, features), ValueError, "needs queries"),
        (lambda: knn.ResidualBlock(2, 4, 1.0)(points, features, queries=points[:3]), ValueError, "not strided"),
        (lambda: knn.UnaryBlock(2, 4)(torch.rand(5, 3)), ValueError, "in_channels=2"),
    ]
    for call, error, match in cases:
        with pytest.raises(error, match=match):
            call()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_device_mismatch():
    layer = knn.KPConv(1, 2, radius=1.0).cuda()
    with pytest.raises(ValueError, match="the layer is on cuda"):
        layer(torch.rand(5, 3), torch.ones(5, 1))
