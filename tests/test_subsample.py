"""grid_subsample against a float64 numpy reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from clouds import clustered, lidar_scan, uniform, with_duplicates
from hypothesis import given, settings
from hypothesis import strategies as st
from neighbor_reference import subsample_points_reference, subsample_reference

from kdd_warp import grid_subsample
from kdd_warp.models.pyramid import PRESETS, build_pyramid

CLOUDS = {
    "uniform": lambda: (uniform(5000, 1, extent=6.0), 0.5),
    "clustered": lambda: (clustered(5000, 2), 0.1),
    "duplicates": lambda: (with_duplicates(3000, 3), 0.3),
    "lidar_km": lambda: (lidar_scan(4, beams=16, columns=600, origin=(950.0, -1000.0, 2.0)), 0.3),
    "indoor_cm": lambda: (uniform(5000, 5, extent=0.5), 0.01),
}


@pytest.mark.parametrize("name", CLOUDS)
@pytest.mark.parametrize("mode", ["first", "barycenter", "center_nearest"])
def test_matches_reference(name, mode, device):
    pts, voxel = CLOUDS[name]()
    result = grid_subsample(torch.from_numpy(pts).to(device), voxel, mode=mode)
    sub, sub_lengths, inverse = result.points, result.lengths, result.inverse
    ref_inverse, _, ref_lengths = subsample_reference(pts, voxel)
    assert sub.device.type == device and inverse.dtype == torch.int64 and sub_lengths.dtype == torch.int64
    np.testing.assert_array_equal(inverse.cpu().numpy(), ref_inverse)
    np.testing.assert_array_equal(sub_lengths.cpu().numpy(), ref_lengths)
    assert_subsample_points(sub.cpu().numpy(), pts, voxel, mode)


def assert_subsample_points(got, pts, voxel, mode, lengths=None):
    """Each output row against the float64 reference of its mode: the lowest-index point (exactly), the mean of the
    voxel's points (to the float32 accumulation's rounding), or a point of the voxel at the minimal centre
    distance (ties may break differently under the kernel's float32 distances)."""
    want = subsample_points_reference(pts, voxel, mode, lengths)
    p64 = np.asarray(pts, dtype=np.float64)
    scale = 1 + np.abs(p64).max(initial=0)
    assert got.shape == want.shape
    if mode == "first":
        np.testing.assert_array_equal(got, want.astype(got.dtype))
    elif mode == "barycenter":
        ulp = np.finfo(np.float32).eps * np.abs(p64).max(initial=0)  # the float32 output's own rounding
        np.testing.assert_allclose(got, want, atol=1e-5 * voxel + ulp, rtol=0)
    else:
        np.testing.assert_array_equal(np.floor(got / voxel), np.floor(want / voxel))
        centre = (np.floor(want / voxel) + 0.5) * voxel
        np.testing.assert_allclose(np.linalg.norm(got - centre, axis=1), np.linalg.norm(want - centre, axis=1),
                                   atol=1e-6 * scale)
        inputs = set(map(tuple, np.asarray(pts).tolist()))
        assert all(tuple(g) in inputs for g in got.tolist()), "an output point is not an input point"


def test_floor_cells_around_zero(device):
    """Cells [-v, 0) and [0, v) are distinct: no double-width cell at the origin."""
    pts = torch.tensor([[-0.1, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.0, 0.0], [-0.25, 0.0, 0.0]], device=device)
    sub, lengths, inverse = grid_subsample(pts, 0.25, mode="first")
    assert inverse.tolist() == [0, 1, 1, 0] and lengths.tolist() == [2]


def test_batches_never_mix(device):
    a = uniform(1000, 7, extent=2.0)
    b = uniform(700, 8, extent=2.0)
    pts = torch.from_numpy(np.concatenate([a, b])).to(device)
    sub, lengths, inverse = grid_subsample(pts, 0.4, torch.tensor([1000, 700], device=device), mode="barycenter")
    ra, _, la = subsample_reference(a, 0.4)
    rb, _, lb = subsample_reference(b, 0.4)
    assert lengths.tolist() == [int(la[0]), int(lb[0])]
    np.testing.assert_array_equal(inverse.cpu().numpy(), np.concatenate([ra, rb + la[0]]))
    assert sub.shape == (int(la[0] + lb[0]), 3)


def test_empty_and_float64(device):
    sub, lengths, inverse = grid_subsample(torch.zeros((0, 3), device=device), 0.1)
    assert sub.shape == (0, 3) and lengths.tolist() == [0] and inverse.shape == (0,)
    pts = torch.from_numpy(uniform(300, 9)).double().to(device)
    sub, lengths, inverse = grid_subsample(pts, 1.0, lengths=torch.tensor([0, 300, 0], device=device), mode="first")
    assert sub.dtype == torch.float64 and lengths[0] == 0 and lengths[2] == 0
    _, ref_first, _ = subsample_reference(pts.cpu().numpy(), 1.0)
    np.testing.assert_array_equal(sub.cpu().numpy(), pts.cpu().numpy()[ref_first])


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"points": torch.zeros(3, 4)}, ValueError, "points"),
        ({"points": torch.tensor([[float("nan"), 0, 0]])}, ValueError, "NaN"),
        ({"voxel_size": 0.0}, ValueError, "voxel_size"),
        ({"voxel_size": float("inf")}, ValueError, "voxel_size"),
        ({"mode": "median"}, ValueError, "mode"),
        ({"lengths": torch.tensor([1, 1])}, ValueError, "lengths"),
        ({"points": torch.tensor([[-1000.0, 0, 0], [1000.0, 0, 0]]), "voxel_size": 1e-4}, ValueError, "voxel_size"),
    ],
)
def test_rejects_bad_input(kwargs, error, match):
    args = {"points": torch.zeros(3, 3), "voxel_size": 0.5}
    args.update(kwargs)
    with pytest.raises(error, match=match):
        grid_subsample(**args)


@settings(max_examples=30, deadline=None)
@given(
    sizes=st.lists(st.integers(0, 60), min_size=1, max_size=4),
    voxel=st.floats(0.05, 1.5),
    seed=st.integers(0, 2**16),
    mode=st.sampled_from(["first", "barycenter", "center_nearest"]),
)
def test_inverse_consistency(sizes, voxel, seed, mode):
    rng = np.random.default_rng(seed)
    pts = torch.from_numpy(rng.uniform(-2, 2, (sum(sizes), 3)).astype(np.float32))
    sub, lengths, inverse = grid_subsample(pts, voxel, torch.tensor(sizes), mode=mode)
    assert lengths.sum() == sub.shape[0] and inverse.shape == (len(pts),)
    ref_inverse, _, ref_lengths = subsample_reference(pts.numpy(), voxel, sizes)
    np.testing.assert_array_equal(inverse.numpy(), ref_inverse)
    np.testing.assert_array_equal(lengths.numpy(), ref_lengths)
    assert_subsample_points(sub.numpy(), pts.numpy(), voxel, mode, sizes)
    assert torch.equal(torch.unique(inverse), torch.arange(sub.shape[0]))
    starts = np.cumsum([0, *sizes])
    out_starts = np.cumsum([0, *lengths.tolist()])
    for b in range(len(sizes)):
        rows = inverse[starts[b] : starts[b + 1]]
        assert ((rows >= out_starts[b]) & (rows < out_starts[b + 1])).all()
    # output rows are ordered by their first point
    firsts = torch.full((sub.shape[0],), len(pts)).scatter_reduce(0, inverse, torch.arange(len(pts)), "amin")
    assert (firsts[1:] > firsts[:-1]).all()


def test_pyramid_levels_are_barycentres():
    """TCKDD's level 0 is the per-voxel mean of the input at ``v`` (not a first point), level 1 the per-voxel
    mean of level 0 at ``2v`` (numpy float64 reference)."""
    pts = lidar_scan(2, beams=16, columns=300)
    v = PRESETS["kitti"].voxel_size
    pyramid = build_pyramid(torch.from_numpy(pts), [len(pts)], PRESETS["kitti"], levels=2)
    level0, level1 = (p.numpy() for p in pyramid.points)
    assert_subsample_points(level0, pts, v, "barycenter")
    assert_subsample_points(level1, level0, 2 * v, "barycenter")


@pytest.mark.parametrize("mode", ["first", "barycenter", "center_nearest"])
def test_batch_clouds_have_their_own_bounds(device, mode):
    """Each cloud of a batch has its own lowest voxel: a cloud 5e6 m away subsamples as it does alone, and a NaN or
    a cloud too wide for the voxel keys in any one cloud of the batch raises."""
    near, far = uniform(400, 11, extent=3.0), uniform(300, 12, extent=3.0) + 5e6
    pts = torch.from_numpy(np.concatenate([near, far])).to(device)
    got = grid_subsample(pts, 0.5, torch.tensor([400, 0, 300], device=device), mode=mode)
    alone = [grid_subsample(torch.from_numpy(c).to(device), 0.5, mode=mode) for c in (near, far)]
    expected = torch.cat([a.points for a in alone]).cpu().numpy()
    if mode == "barycenter" and device != "cpu":  # CUDA's float32 atomic sums add in the threads' order: an ulp
        ulp = np.finfo(np.float32).eps  # of the local sums (|x| < 3), and so of the float32 output's rounding
        np.testing.assert_allclose(got.points.cpu().numpy(), expected, rtol=4 * ulp, atol=4 * 3 * ulp)
    else:
        np.testing.assert_array_equal(got.points.cpu().numpy(), expected)
    assert got.lengths.tolist() == [len(alone[0].points), 0, len(alone[1].points)]
    wide = torch.tensor([[0.0, 0, 0], [0.5, 0, 0], [-1000.0, 0, 0], [1000.0, 0, 0]], device=device)
    with pytest.raises(ValueError, match="voxel_size"):
        grid_subsample(wide, 1e-4, torch.tensor([2, 2], device=device), mode=mode)
    bad = pts.clone()
    bad[-1, 2] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        grid_subsample(bad, 0.5, torch.tensor([400, 0, 300], device=device), mode=mode)


@pytest.mark.parametrize("mode", ["first", "barycenter", "center_nearest"])
def test_subsample_counts_are_the_lengths_on_the_host(device, mode):
    """:func:`subsample_counts` returns the subsample and its voxels per cloud as host ints equal to the lengths
    tensor (empty clouds included), from the same read."""
    from kdd_warp.ops.subsample import subsample, subsample_counts

    rng = np.random.default_rng(4)
    pts = torch.as_tensor(rng.uniform(-3, 3, (90, 3)) + 5e6, device=device)
    lengths = [40, 0, 50]
    got, counts = subsample_counts(pts, 0.7, lengths, mode)
    assert counts == got.lengths.tolist() and all(isinstance(c, int) for c in counts) and counts[1] == 0
    want = subsample(pts, 0.7, lengths, mode)
    assert torch.equal(got.points, want.points) and torch.equal(got.inverse, want.inverse)
    assert subsample_counts(pts[:0], 0.7, [0], mode)[1] == [0]


@pytest.mark.parametrize("offset", [0.0, 5e6])
def test_first_rows(device, offset):
    """``first_rows``: each voxel's lowest row, cloud by cloud in output order, also 5e6 m from the origin (an
    offset of whole voxels, so the reference's voxels are the same)."""
    from kdd_warp.ops.subsample import first_rows

    pts = np.concatenate([uniform(2000, 3, extent=6.0), with_duplicates(1000, 4)]) + offset
    lengths = [0, 2000, 1000]
    rows, voxels = first_rows(torch.from_numpy(pts).to(device), 0.25, lengths)
    _, ref_first, ref_lengths = subsample_reference(pts - offset, 0.25, lengths)
    np.testing.assert_array_equal(rows.cpu().numpy(), ref_first)
    assert voxels == ref_lengths.tolist() and rows.dtype == torch.int64
    empty, none = first_rows(torch.zeros((0, 3), device=device), 0.25, [0])
    assert empty.shape == (0,) and none == [0]
