"""NMS keypoint selection (``local_minima``) on a 64-beam scan: the chunked two-pass search (kdd_warp) vs the previous
one-table search that widened its rows to the densest neighbourhood (``N × max count`` entries).

Run: ``pytest bench/bench_keypoints.py --benchmark-only -s``. Every 4th point of the 120k scan (30k points: the
one-table search on the full scan at 2 m would take a 9.7 GiB table), radii 0.5 m and 2 m; the largest table
(entries) is printed beside the timings.
"""

from __future__ import annotations

import pytest
import torch
from clouds import lidar_scan

from kdd_warp.models import keypoints
from kdd_warp.ops.neighbors import radius_search

ROUNDS = {"rounds": 3, "warmup_rounds": 1, "iterations": 1}


def one_table_minima(points: torch.Tensor, score: torch.Tensor, radius: float) -> torch.Tensor:
    """The previous algorithm: one ``[N, W]`` table, ``W`` widened to the largest neighbour count."""
    n, width = points.shape[0], 32
    while True:
        neighbors, _, counts = radius_search(points, points, radius, width, [n], [n], exact_counts=True)
        if int(counts.max()) <= width:
            break
        width = int(counts.max())
    rows = torch.arange(n)
    return rows[~keypoints._beaten(score, rows, neighbors)]


@pytest.fixture(scope="module")
def scan():
    points = torch.from_numpy(lidar_scan(seed=0)[::4].copy())
    return points, torch.rand(points.shape[0], generator=torch.Generator().manual_seed(0))


def _entries(monkeypatch, fn, *args) -> int:
    tables = []
    real = keypoints.radius_search

    def recording(queries, supports, radius, width, *rest, **kwargs):
        tables.append(queries.shape[0] * width)
        return real(queries, supports, radius, width, *rest, **kwargs)

    monkeypatch.setattr(keypoints, "radius_search", recording)
    globals()["radius_search"] = recording
    try:
        fn(*args)
    finally:
        globals()["radius_search"] = real
        monkeypatch.undo()
    return max(tables)


@pytest.mark.parametrize("radius", [0.5, 2.0])
@pytest.mark.parametrize("impl", ["kdd_warp_chunked", "one_table"])
def test_nms(benchmark, scan, radius, impl, monkeypatch):
    benchmark.group = f"nms 30k r={radius}"
    fn = keypoints.local_minima if impl.startswith("kdd_warp") else one_table_minima
    points, score = scan
    entries = _entries(monkeypatch, fn, points, score, radius)
    out = benchmark.pedantic(fn, args=(points, score, radius), **ROUNDS)
    assert torch.equal(out, keypoints.local_minima(points, score, radius))
    print(f"\n{impl} r={radius}: {out.numel()} minima, largest neighbour table {entries} entries "
          f"({entries * 12 / 2**20:.1f} MiB)")
