"""The block-split map search (``kernels/voxel_search.py``) against the one-thread search, answer for answer; and
the split system launch against the in-thread one with the CPU's blocks of 32 cooperative threads."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import warp as wp
from kdd_warp.kernels import voxel_map as VM
from kdd_warp.kernels import voxel_search as VS
from test_voxel_map import assert_steps_match_uncached, planar_voxels

from kdd_warp import _warp
from kdd_warp.structures.voxel_map import ScanInputs, VoxelHashMap

wp.set_module_options({"enable_backward": False, "block_dim": VS.BLOCK_DIM})


@wp.kernel
def _both_searches(queries: wp.array(dtype=wp.vec3), voxel: wp.float64, table: VM.VoxelTable,
                   points: wp.array2d(dtype=wp.vec3), distances: wp.array3d(dtype=float),
                   surfels: wp.array2d(dtype=wp.int32)):
    """Block ``i``: query ``i`` by :func:`VS.block_search` (row 0 of the outputs) and by :func:`VM.search` (row 1):
    the nearest point, the four squared distances, the surfel slot."""
    i, lane = wp.tid()
    q = queries[i]
    p, d2, second_d2, s, sd2, second_sd2 = VS.block_search(q, voxel, table, lane)
    if lane == 0:
        rp, rd2, rsecond_d2, rs, rsd2, rsecond_sd2 = VM.search(q, voxel, table)
        points[0, i] = p
        points[1, i] = rp
        surfels[0, i] = s
        surfels[1, i] = rs
        found = wp.vec4(d2, second_d2, sd2, second_sd2)
        reference = wp.vec4(rd2, rsecond_d2, rsd2, rsecond_sd2)
        for j in range(4):
            distances[0, i, j] = found[j]
            distances[1, i, j] = reference[j]


@pytest.fixture
def blocks(device):
    """On the CPU, tiled launches in blocks of 32 cooperative threads (Warp's default there is one thread)."""
    saved = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = True
    yield device
    wp.config.enable_cpu_blocks = saved


def tied_map(device: str) -> tuple[VoxelHashMap, np.ndarray]:
    """A unit-voxel map with surfels, duplicate points and point pairs mirrored across voxel faces, and queries:
    random ones, ones on the stored points, and ones halfway between mirrored pairs (equal distances to points of two
    voxels: the first voxel met must win)."""
    rng = np.random.default_rng(23)
    halfway = np.array([[1.5, -2.0, 1.5], [-2.0, 1.5, -1.5], [2.5, 2.5, -3.0]])  # on faces between point voxels
    step = np.eye(3)[[1, 0, 2]] / 64  # across each face
    mirrored = np.concatenate([halfway - step, halfway + step])
    pts = np.concatenate([rng.uniform(-4, 4, (1200, 3)), planar_voxels(rng, noise=0.0), mirrored])
    pts = np.concatenate([pts, pts[:150]])  # duplicates: ties within a voxel
    m = VoxelHashMap(voxel_size=1.0, min_point_distance=0.0, plane_tolerance=0.01, device=device)
    m.insert(torch.tensor(pts, device=device))
    queries = np.concatenate([rng.uniform(-6, 6, (600, 3)), pts[::7], halfway, pts[:20] + 0.5])
    return m, queries.astype(np.float32)


def test_block_search_equals_the_one_thread_search(blocks):
    """Every answer of the block's search equals the one-thread search's exactly, ties and empty neighbourhoods
    included."""
    device = blocks
    m, queries = tied_map(device)
    n = queries.shape[0]
    points = torch.zeros((2, n, 3), dtype=torch.float32, device=device)
    distances = torch.zeros((2, n, 4), dtype=torch.float32, device=device)
    surfels = torch.zeros((2, n), dtype=torch.int32, device=device)
    q = torch.tensor(queries, device=device)
    with _warp.scoped(q) as wdevice:
        wp.launch_tiled(_both_searches, dim=[n], device=wdevice, block_dim=VS.BLOCK_DIM,
                        inputs=[_warp.to_warp(q, wp.vec3), wp.float64(m.voxel_size), m._table,
                                _warp.to_warp(points, wp.vec3), _warp.to_warp(distances),
                                _warp.to_warp(surfels)])
    points, distances, surfels = points.cpu().numpy(), distances.cpu().numpy(), surfels.cpu().numpy()
    np.testing.assert_array_equal(distances[0], distances[1])
    np.testing.assert_array_equal(surfels[0], surfels[1])
    np.testing.assert_array_equal(points[0], points[1])
    assert (surfels[0] >= 0).any() and np.isinf(distances[0, :, 0]).any() and (distances[0, :, 0] == 0).any()
    halfway = distances[0, -23:-20]  # the mirrored pairs: two points at one distance
    assert (halfway[:, 0] == halfway[:, 1]).all() and (halfway[:, 0] == 1 / 64**2).all()


@pytest.mark.parametrize("motion", ["converging", "jumps"])
def test_split_system_equals_in_thread_one(blocks, motion):
    """The split system launch (a block a point, its search cache carried over the steps) gives the in-thread
    uncached system at every step: the same pairs, sums equal to rounding (a point's terms are added in another
    order)."""
    device = blocks
    m, queries = tied_map(device)
    rng = np.random.default_rng(3)
    source = torch.tensor(np.concatenate([rng.uniform(-4, 12, (400, 3)), queries[-200:]]), dtype=torch.float32,
                          device=device)
    inputs = ScanInputs(device, split=True)
    assert_steps_match_uncached(m, source, inputs, motion, rng, 5)
    assert inputs.split_searches
