"""kpconv against the torch gather oracle (float64), gradients, gradcheck, edge cases, boundary errors."""

from __future__ import annotations

import pytest
import torch
from kpconv_reference import kpconv_reference

from kdd_warp.ops.kpconv import kpconv

RADIUS = 0.35


def make_case(device, m=40, n=60, h=24, c_in=5, c_out=4, k=15, dtype=torch.float32, seed=0, isolated=True):
    """Random clouds in a unit cube, radius neighbours padded with N (H above the largest count)."""
    g = torch.Generator().manual_seed(seed)
    s = torch.rand(n, 3, generator=g, dtype=torch.float64)
    q = torch.rand(m, 3, generator=g, dtype=torch.float64)
    if isolated and m:
        q[0] = 10.0  # no support in range: an all-padding row
    d = torch.cdist(q, s) if n else torch.zeros(m, 0, dtype=torch.float64)
    order = torch.argsort(torch.where(d <= RADIUS, d, torch.inf), dim=1)[:, :h]
    within = torch.gather(d, 1, order) <= RADIUS if n else torch.zeros(m, 0, dtype=torch.bool)
    neighbors = torch.where(within, order, torch.full_like(order, n))
    if neighbors.shape[1] < h:
        neighbors = torch.cat([neighbors, torch.full((m, h - neighbors.shape[1]), n)], 1)
    kp = torch.randn(k, 3, generator=g, dtype=torch.float64) * 0.12
    f = torch.randn(n, c_in, generator=g, dtype=torch.float64)
    w = torch.randn(k, c_in, c_out, generator=g, dtype=torch.float64)
    to = {"device": device, "dtype": dtype}
    return q.to(**to), s.to(**to), neighbors.to(device), f.to(**to), kp.to(**to), w.to(**to)


@pytest.fixture(params=["one channel a thread", "all channels a thread"])
def layout(request, monkeypatch):
    """Both kernel layouts on every device: one channel a thread (CUDA's, the sums in registers for K <= 16) and a
    thread's block of channels (the CPU's)."""
    import kdd_warp.ops.kpconv as op

    monkeypatch.setattr(op, "CHANNEL_DEVICES", ("cpu", "cuda") if request.param == "one channel a thread" else ())
    return request.param


def reference64(case, sigma, normalize):
    return kpconv_reference(*[t.double() if t.is_floating_point() else t for t in case], sigma, normalize)


@pytest.mark.parametrize("normalize", [None, "valid", "positive"])
@pytest.mark.parametrize("shape", [dict(), dict(c_in=1), dict(h=40, c_in=7, c_out=3), dict(k=1, m=5), dict(k=17)])
def test_forward_matches_reference(device, normalize, shape, layout):
    case = make_case(device, **shape)
    assert int((case[2] < case[1].shape[0]).sum(1).max()) < case[2].shape[1] or shape.get("k") == 1
    out = kpconv(*case, 0.2, normalize)
    ref = reference64(case, 0.2, normalize)
    assert out.dtype == torch.float32 and out.device == case[0].device
    assert float(ref.abs().max()) > 0.1
    torch.testing.assert_close(out.double(), ref, rtol=1e-5, atol=1e-5 * float(ref.abs().max()))
    assert torch.all(out[0] == 0)  # the isolated query


def test_forward_float64_and_large_c_chunks(device, monkeypatch, layout):
    import kdd_warp.ops.kpconv as op

    for budget in ("CHUNK_ELEMENTS", "CUDA_CHUNK_ELEMENTS"):
        monkeypatch.setattr(op, budget, 15 * 6 * 7)  # 7 rows per chunk: several chunks
    case = make_case(device, c_in=6, dtype=torch.float64)
    torch.testing.assert_close(kpconv(*case, 0.25, "valid"), reference64(case, 0.25, "valid"), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("normalize", [None, "positive"])
def test_gradients_match_reference(device, normalize, monkeypatch, layout):
    import kdd_warp.ops.kpconv as op

    for budget in ("CHUNK_ELEMENTS", "CUDA_CHUNK_ELEMENTS"):
        monkeypatch.setattr(op, budget, 15 * 5 * 9)
    case = [t.requires_grad_() if t.is_floating_point() else t for t in make_case(device, dtype=torch.float64)]
    ref_case = [t.detach().clone().requires_grad_() if t.is_floating_point() else t for t in case]
    grad = torch.randn(case[0].shape[0], case[5].shape[2], dtype=torch.float64, device=device)
    (kpconv(*case, 0.2, normalize) * grad).sum().backward()
    (kpconv_reference(*ref_case, 0.2, normalize) * grad).sum().backward()
    for name, i in (("q", 0), ("s", 1), ("features", 3), ("weights", 5)):
        assert float(ref_case[i].grad.abs().max()) > 0, name
        torch.testing.assert_close(case[i].grad, ref_case[i].grad, rtol=1e-10, atol=1e-10, msg=name)
    assert case[4].grad is None  # kernel points are constants


def test_gradcheck(device, layout):
    q, s, nb, f, kp, w = make_case(device, m=8, n=12, h=10, c_in=2, c_out=2, k=4, dtype=torch.float64, seed=3)
    for t in (q, s, f, w):
        t.requires_grad_()
    assert torch.autograd.gradcheck(lambda q, s, f, w: kpconv(q, s, nb, f, kp, w, 0.3, "valid"), (q, s, f, w))


def test_grad_only_features_and_non_contiguous_grad(device):
    case = make_case(device, dtype=torch.float64)
    f = case[3].clone().requires_grad_()
    out = kpconv(case[0], case[1], case[2], f, case[4], case[5], 0.2)
    grad = torch.randn(out.shape[1], out.shape[0], dtype=torch.float64, device=device).t()  # non-contiguous
    (out * grad).sum().backward()
    f_ref = case[3].clone().requires_grad_()
    (kpconv_reference(case[0], case[1], case[2], f_ref, case[4], case[5], 0.2) * grad).sum().backward()
    torch.testing.assert_close(f.grad, f_ref.grad)


def test_adversarial_duplicates_and_coincident_points(device, layout):
    q, s, nb, f, kp, w = make_case(device, dtype=torch.float64, isolated=False)
    kp[0] = 0.0
    s[5] = q[3]  # a support exactly on the centre kernel point of query 3
    nb[3, :4] = 5  # and listed several times
    torch.testing.assert_close(kpconv(q, s, nb, f, kp, w, 0.2), kpconv_reference(q, s, nb, f, kp, w, 0.2))


def test_empty_inputs(device):
    q, s, nb, f, kp, w = make_case(device, m=0)
    assert kpconv(q, s, nb, f, kp, w, 0.2).shape == (0, 4)
    q, s, nb, f, kp, w = make_case(device, n=0)
    out = kpconv(q, s, nb, f, kp, w, 0.2, "positive")
    assert out.shape == (40, 4) and torch.all(out == 0)


def test_errors(device):
    q, s, nb, f, kp, w = make_case(device)
    with pytest.raises(ValueError, match="sigma"):
        kpconv(q, s, nb, f, kp, w, 0.0)
    with pytest.raises(ValueError, match="neighbors"):
        kpconv(q, s, nb + 1, f, kp, w, 0.2)
    with pytest.raises(ValueError, match="neighbors"):
        kpconv(q, s, nb - 1 - s.shape[0], f, kp, w, 0.2)
    with pytest.raises(TypeError, match="neighbors"):
        kpconv(q, s, nb.int(), f, kp, w, 0.2)
    bad = f.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="features"):
        kpconv(q, s, nb, bad, kp, w, 0.2)
    with pytest.raises(ValueError, match="features"):
        kpconv(q, s, nb, f[1:], kp, w, 0.2)
    with pytest.raises(ValueError, match="weights"):
        kpconv(q, s, nb, f, kp, w[1:], 0.2)
    with pytest.raises(TypeError, match="weights"):
        kpconv(q, s, nb, f, kp, w.double(), 0.2)
    with pytest.raises(ValueError, match="q_points"):
        kpconv(q[:, :2], s, nb, f, kp, w, 0.2)
    with pytest.raises(ValueError, match="normalize"):
        kpconv(q, s, nb, f, kp, w, 0.2, "mean")
    with pytest.raises(ValueError, match="kernel_points"):
        kpconv(q, s, nb, f, kp[:0], w[:0], 0.2)
    if torch.cuda.is_available():
        other = "cpu" if device != "cpu" else "cuda"
        with pytest.raises(ValueError, match="features"):
            kpconv(q, s, nb, f.to(other), kp, w, 0.2)


@pytest.mark.parametrize("inputs", ["features", "weights", "points", "all"])
def test_double_backward_raises(device, inputs):
    """The backward pass runs Warp kernels that autograd cannot see: differentiating it (a double backward, e.g. a
    gradient penalty) is a clear RuntimeError on every path, never a silently wrong or partial second derivative."""
    case = list(make_case(device, m=8, n=12, h=10, c_in=2, c_out=2, k=4, dtype=torch.float64, seed=3))
    rows = {"features": [3], "weights": [5], "points": [0, 1], "all": [0, 1, 3, 5]}[inputs]
    for i in rows:
        case[i].requires_grad_()
    out = kpconv(*case, 0.3, "valid")
    grads = torch.autograd.grad(out.square().sum(), [case[i] for i in rows], create_graph=True)
    with pytest.raises(RuntimeError, match="once_differentiable"):
        sum(g.square().sum() for g in grads).backward()
