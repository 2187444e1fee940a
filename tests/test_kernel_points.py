"""Kernel point disposition: centre, mean radius, repulsion, determinism, stored in the model state."""

from __future__ import annotations

import pytest
import torch

import kdd_warp.models.tckdd as tckdd
from kdd_warp.models.kernel_points import kernel_points


def test_disposition():
    kp = kernel_points(15, radius=0.9, seed=0).double()
    assert kp.shape == (15, 3) and torch.all(kp[0] == 0)
    norms = kp[1:].norm(dim=1)
    assert abs(float(norms.mean()) - 0.66 * 0.9) < 1e-6
    assert float(norms.max()) <= 0.66 * 0.9 * 1.5
    distances = torch.cdist(kp, kp) + torch.eye(15, dtype=torch.float64) * 1e9
    # 15 points spread by repulsion sit far apart; 14 random points in the same ball would not
    assert float(distances.min()) > 0.4 * 0.9
    g = torch.Generator().manual_seed(0)
    random = torch.randn(14, 3, generator=g, dtype=torch.float64)
    random = random / random.norm(dim=1, keepdim=True) * torch.rand(14, 1, generator=g, dtype=torch.float64) ** (1 / 3)
    random = random / random.norm(dim=1).mean() * 0.66 * 0.9
    assert float((torch.cdist(random, random) + torch.eye(14) * 1e9).min()) < float(distances.min())


def test_deterministic_per_seed():
    assert torch.equal(kernel_points(15, seed=3), kernel_points(15, seed=3))
    assert not torch.allclose(kernel_points(15, seed=3), kernel_points(15, seed=4))
    assert torch.allclose(kernel_points(15, radius=2.0, seed=3), 2.0 * kernel_points(15, radius=1.0, seed=3))
    assert kernel_points(1).shape == (1, 3)
    with pytest.raises(ValueError, match="k"):
        kernel_points(0)


def test_model_state_restores_kernel_points(tmp_path, monkeypatch):
    model = tckdd.TCKDD(width=0.0625, seed=5)
    path = tmp_path / "m.pt"
    model.save(path)
    saved = {k: v for k, v in model.state_dict().items() if k.endswith("kernel_points")}
    assert len(saved) == 1 + 1 + 4 * 3  # one KPConv per block
    first = next(iter(saved.values()))
    assert torch.allclose(first, kernel_points(15, 0.9, seed=5))

    def forbidden(*args, **kwargs):
        raise AssertionError("load must not regenerate kernel points")

    monkeypatch.setattr(tckdd, "kernel_points", forbidden)
    loaded = tckdd.TCKDD.load(path)
    for k, v in loaded.state_dict().items():
        if k.endswith("kernel_points"):
            assert torch.equal(v, saved[k]), k
