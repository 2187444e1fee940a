"""kdd_warp ``fpfh`` / ``ransac_register`` vs Open3D on the same inputs, Open3D also at one thread.

CPU: ``pytest bench/bench_registration.py -s`` (needs open3d and ../shared/data/small_gicp_pair). Both
sides get the same voxelised clouds, the same normals (Open3D's) and the same mutual FPFH correspondences;
RANSAC runs the same number of hypotheses (Open3D's early exit is off: confidence 1). Open3D at one thread
runs in a subprocess with ``OMP_NUM_THREADS=1`` (``python bench/bench_registration.py --open3d-one-thread``).

Whole pipelines on the real LiDAR pairs (``test_register``, needs open3d and ../shared/data): kdd_warp's default
``register()`` (FPFH on a CPU), ``register(descriptor="tckdd")`` and Open3D's global-registration recipe (same
voxel, FPFH, feature RANSAC 100k / 0.999, two point-to-plane ICP stages) on the three outdoor pairs, each under
two random z-turns of the source (6 registrations); recall = RTE < 2 m and RRE < 5°, with the errors.

CUDA: ``python bench/bench_registration.py --cuda`` times hypothesis scoring (100k hypotheses × 5k
correspondences) and a whole ``ransac_register`` with CUDA events (see :func:`cuda_scoring`).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "small_gicp_pair"
VOXEL, NORMAL_RADIUS, FEATURE_RADIUS, MAX_NN = 0.3, 0.6, 1.5, 100
HYPOTHESES, THRESHOLD, EDGE_RATIO = 1000, 0.45, 0.8
ROUNDS = 3
TIMES: dict[str, dict[str, float]] = {"fpfh": {}, "ransac": {}}


def open3d_inputs():
    """Voxelised small_gicp pair with Open3D normals, FPFH features and mutual correspondences."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    clouds = [o3d.io.read_point_cloud(str(DATA / f)).voxel_down_sample(VOXEL) for f in ("source.ply", "target.ply")]
    for c in clouds:
        c.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=NORMAL_RADIUS, max_nn=30))
    param = o3d.geometry.KDTreeSearchParamHybrid(radius=FEATURE_RADIUS, max_nn=MAX_NN)
    features = [reg.compute_fpfh_feature(c, param) for c in clouds]
    corr = reg.correspondences_from_features(*features, mutual_filter=True)
    return o3d, clouds, param, corr


def open3d_runs(o3d, clouds, param, corr):
    reg = o3d.pipelines.registration
    checkers = [reg.CorrespondenceCheckerBasedOnEdgeLength(EDGE_RATIO)]
    criteria = reg.RANSACConvergenceCriteria(HYPOTHESES, 1.0)
    return {
        "fpfh": lambda: reg.compute_fpfh_feature(clouds[0], param),
        "ransac": lambda: reg.registration_ransac_based_on_correspondence(
            clouds[0], clouds[1], corr, THRESHOLD, reg.TransformationEstimationPointToPoint(), 3, checkers, criteria),
    }


def _wall_times(fn, calls: int) -> list[float]:
    """Wall times (s) of ``calls`` calls of ``fn`` after one warm-up call."""
    fn()
    times = []
    for _ in range(calls):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return times


def _open3d_one_thread() -> dict[str, float]:
    out = subprocess.run([sys.executable, __file__, "--open3d-one-thread"], capture_output=True, text=True,
                         env={**os.environ, "OMP_NUM_THREADS": "1"}, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def inputs():
    pytest.importorskip("open3d")
    torch.set_num_threads(1)  # per-core comparison; on a loaded 2-core host torch's thread pool stalls tiny ops
    if not DATA.is_dir():
        pytest.skip(f"no data at {DATA}")
    return open3d_inputs()


@pytest.fixture(scope="module")
def one_thread(inputs):
    return _open3d_one_thread()


def _report(op: str) -> None:
    times = TIMES[op]
    if "kdd_warp" in times:
        for name, t in times.items():
            print(f"\n{op:7s} {name:16s} {t * 1e3:9.1f} ms  ({t / times['kdd_warp']:.2f}× kdd_warp)", end="")


def _time(benchmark, op: str, system: str, inputs, one_thread, kdd_warp_run) -> None:
    """Time ``op`` for ``system`` (Open3D's runs from :func:`open3d_runs`, the one-thread figure from the
    subprocess, kdd_warp's ``kdd_warp_run()``) and print the figures so far."""
    benchmark.group = op
    if system == "open3d_1thread":
        TIMES[op][system] = one_thread[op]
        pytest.skip(f"timed in a one-thread subprocess: {one_thread[op] * 1e3:.1f} ms")
    run = kdd_warp_run() if system == "kdd_warp" else open3d_runs(*inputs)[op]
    run()
    benchmark.pedantic(run, rounds=ROUNDS, iterations=1)
    TIMES[op][system] = benchmark.stats.stats.median
    _report(op)


@pytest.mark.parametrize("system", ["open3d", "open3d_1thread", "kdd_warp"])
def test_fpfh(benchmark, inputs, one_thread, system):
    from kdd_warp import fpfh

    def kdd_warp_run():
        points, normals = (torch.from_numpy(np.asarray(a)) for a in (inputs[1][0].points, inputs[1][0].normals))
        return lambda: fpfh(points, normals, FEATURE_RADIUS, MAX_NN)

    _time(benchmark, "fpfh", system, inputs, one_thread, kdd_warp_run)


@pytest.mark.parametrize("system", ["open3d", "open3d_1thread", "kdd_warp"])
def test_ransac(benchmark, inputs, one_thread, system):
    from kdd_warp import ransac_register

    def kdd_warp_run():
        src, tgt = (torch.from_numpy(np.asarray(c.points)) for c in inputs[1])
        pairs = torch.from_numpy(np.asarray(inputs[3]).astype(np.int64))
        return lambda: ransac_register(src, tgt, pairs, HYPOTHESES, 3, THRESHOLD, EDGE_RATIO)

    _time(benchmark, "ransac", system, inputs, one_thread, kdd_warp_run)


def _nearest_pairs_before(a: torch.Tensor, b: torch.Tensor, tile: int = 1 << 24):
    """Session 5's L2 matching core (the baseline): full distances per 16 M tile, seven passes."""
    b_sq = b.square().sum(1)[None, :]
    nearest = torch.empty(a.shape[0], dtype=torch.int64)
    back_d = torch.full((b.shape[0],), torch.inf)
    back = torch.zeros(b.shape[0], dtype=torch.int64)
    rows = max(1, tile // b.shape[0])
    for r0 in range(0, a.shape[0], rows):
        d = (a[r0:r0 + rows].square().sum(1, keepdim=True) - 2.0 * (a[r0:r0 + rows] @ b.T) + b_sq).clamp_min_(0.0)
        nearest[r0:r0 + rows] = d.min(1)[1]
        col_d, col_i = d.min(0)
        better = col_d < back_d
        back_d, back = torch.where(better, col_d, back_d), torch.where(better, col_i + r0, back)
    return nearest, back


MATCH_TIMES: dict[tuple[int, int], dict[str, float]] = {}


@pytest.mark.parametrize("size", [(5000, 32), (5000, 33), (20000, 32)], ids=["5k-tckdd", "5k-fpfh", "20k-tckdd"])
def test_matching(benchmark, size):
    """Mutual nearest neighbours of two random descriptor sets, one torch thread: ``nearest_pairs`` vs session 5's
    core, interleaved in the same process (3 rounds each, medians)."""
    from kdd_warp.ops.matching import nearest_pairs

    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    a, b = (torch.randn(size, generator=g) for _ in range(2))
    times: dict[str, list[float]] = {"before": [], "after": []}
    for _ in range(ROUNDS):
        for name, fn in (("before", lambda: _nearest_pairs_before(a, b)), ("after", lambda: nearest_pairs(a, b, "l2"))):
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    ours, before = nearest_pairs(a, b, "l2"), _nearest_pairs_before(a, b)
    assert (ours.target == before[0]).float().mean() > 0.999 and (ours.source == before[1]).float().mean() > 0.999
    benchmark.group = "matching"
    benchmark.pedantic(lambda: nearest_pairs(a, b, "l2"), rounds=ROUNDS, iterations=1)
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"\nmatching {size[0]} x {size[0]} x {size[1]}: before {med['before'] * 1e3:.0f} ms, after "
          f"{med['after'] * 1e3:.0f} ms ({med['before'] / med['after']:.1f}x)")


@pytest.mark.parametrize("tile_log2", [22, 23, 24, 25, 26])
def test_mutual_matching_kdd_warp(benchmark, timed, device, tile_log2, monkeypatch):
    """``match_descriptors`` (mutual, L2) of unit 32-d descriptors: 5k x 5k on the CPU, 50k x 50k on CUDA (the GPU
    suite's case) under CUDA tile budgets of 2^tile_log2 scores (the CPU path does not use it: one entry)."""
    from kdd_warp import match_descriptors
    from kdd_warp.ops import matching

    if device == "cpu" and tile_log2 != 24:
        pytest.skip("the CUDA tile budget does not apply on the CPU")
    monkeypatch.setattr(matching, "CUDA_TILE_ELEMENTS", 1 << tile_log2)
    n = 5000 if device == "cpu" else 50_000
    g = torch.Generator().manual_seed(0)
    a, b = (torch.nn.functional.normalize(torch.randn(n, 32, generator=g), dim=1).to(device) for _ in range(2))
    benchmark.group = f"mutual matching {n} x {n} x 32"
    timed(match_descriptors, a, b)


PIPELINE_ROWS: dict[str, list[dict]] = {}


def _open3d_register(src: np.ndarray, tgt: np.ndarray, voxel: float) -> np.ndarray:
    """Open3D's global registration with kdd_warp's radii: FPFH (2v normals, 5v features), mutual feature
    RANSAC (1.5v, edge 0.9, 100k / 0.999), point-to-plane ICP at v/2 (1.5v) then v/4 (0.5v)."""
    import open3d as o3d

    reg = o3d.pipelines.registration

    def cloud(points, size):
        c = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64))).voxel_down_sample(size)
        c.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * size, max_nn=30))
        return c

    s, t = cloud(src, voxel), cloud(tgt, voxel)
    fs, ft = (reg.compute_fpfh_feature(c, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
              for c in (s, t))
    coarse = reg.registration_ransac_based_on_feature_matching(
        s, t, fs, ft, True, 1.5 * voxel, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
        reg.RANSACConvergenceCriteria(100_000, 0.999))
    T = coarse.transformation
    for size, distance in ((voxel / 2, 1.5 * voxel), (voxel / 4, 0.5 * voxel)):
        T = reg.registration_icp(cloud(src, size), cloud(tgt, size), distance, T,
                                 reg.TransformationEstimationPointToPlane()).transformation
    return np.asarray(T)


@pytest.mark.parametrize("system", ["kdd_warp_default", "kdd_warp_tckdd", "kdd_warp_tckdd_all_points", "open3d"])
def test_register(benchmark, system, monkeypatch):
    """Time and recall of whole pipelines on the outdoor pairs (see the module docstring)."""
    pytest.importorskip("open3d")
    sys.path.insert(0, str(Path(__file__).parent))
    from eval_descriptors import errors, real_pairs, rotated

    from kdd_warp import register, registration
    from kdd_warp.registration import auto_voxel_size

    if not DATA.parent.is_dir():
        pytest.skip(f"no data at {DATA.parent}")
    torch.set_num_threads(1)
    pairs = rotated(real_pairs(DATA.parent), seed=1, copies=2)
    if system == "kdd_warp_tckdd_all_points":  # session 5's TCKDD matching: every level-0 point
        monkeypatch.setattr(registration, "TCKDD_KEYPOINTS", 10**9)
    stages: dict = {}

    def kdd(s, t, **kwargs):
        result = register(s, t, **kwargs)
        stages.update(result.timings)
        return result.transformation

    runs = {
        "kdd_warp_default": kdd,
        "kdd_warp_tckdd": lambda s, t: kdd(s, t, descriptor="tckdd"),
        "kdd_warp_tckdd_all_points": lambda s, t: kdd(s, t, descriptor="tckdd"),
        "open3d": lambda s, t: _open3d_register(s, t, auto_voxel_size(torch.from_numpy(s))),
    }
    runs[system](*pairs[0][1:3])  # warm-up: Warp module load, checkpoint load
    rows = PIPELINE_ROWS.setdefault(system, [])

    def run_all():
        for name, src, tgt, T_gt in pairs:
            t = time.perf_counter()
            rte, rre = errors(runs[system](src, tgt), T_gt)
            rows.append({"pair": name, "seconds": time.perf_counter() - t, "rte": rte, "rre": rre,
                         "registered": rte < 2.0 and rre < 5.0, "describe": stages.get("describe", 0.0),
                         "match": stages.get("match", 0.0)})

    benchmark.group = "register"
    benchmark.pedantic(run_all, rounds=1, iterations=1)
    for row in rows:
        print(f"\n{system:17s} {row['pair']:28s} {row['seconds']:6.2f} s  RTE {row['rte'] * 100:6.1f} cm  "
              f"RRE {row['rre']:5.2f}°  describe {row['describe']:5.2f} s  match {row['match'] * 1e3:7.1f} ms", end="")
    times = [r["seconds"] for r in rows]
    recall = sum(r["registered"] for r in rows)
    print(f"\n{system}: recall {recall}/{len(rows)}, median {statistics.median(times):.2f} s, range "
          f"{min(times):.2f}-{max(times):.2f} s")


def cuda_scoring(n_hypotheses: int = 100_000, n_correspondences: int = 5000, repeats: int = 20,
                 device: str = "cuda") -> dict[str, float]:
    """Median milliseconds (CUDA events) of ``score_hypotheses`` for ``n_hypotheses × n_correspondences``
    (goal ≤ 2 ms on an H100), of ``hypothesize``, and of a whole ``ransac_register``, on 50 % outliers."""
    from kdd_warp import ransac_register
    from kdd_warp.ops import ransac as R

    g = torch.Generator(device="cpu").manual_seed(0)
    src = (torch.rand((n_correspondences, 3), generator=g, dtype=torch.float64) * 20 - 10).to(device)
    angle = torch.tensor(0.5, dtype=torch.float64)
    rot = torch.tensor([[angle.cos(), -angle.sin(), 0], [angle.sin(), angle.cos(), 0], [0, 0, 1]],
                       dtype=torch.float64, device=device)
    tgt = src @ rot.T + 1.0
    outliers = torch.rand(n_correspondences, generator=g) < 0.5
    tgt[outliers.to(device)] = (torch.rand((int(outliers.sum()), 3), generator=g, dtype=torch.float64) * 20 - 10).to(
        device)
    pairs = torch.arange(n_correspondences, device=device)[:, None].repeat(1, 2)
    src32, tgt32 = src.float(), tgt.float()

    def timed(fn) -> float:
        fn()
        torch.cuda.synchronize()
        times = []
        for _ in range(repeats):
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            torch.cuda.synchronize()
            times.append(start.elapsed_time(end))
        return statistics.median(times)

    _, rotations, translations, valid = R.hypothesize(src, tgt, n_hypotheses, 3, EDGE_RATIO, 0)
    return {
        "hypotheses": n_hypotheses, "correspondences": n_correspondences,
        "valid_share": float(valid.float().mean()),
        "score_ms": timed(lambda: R.score_hypotheses(rotations, translations, valid, src32, tgt32, 0.1)),
        "score_all_valid_ms": timed(lambda: R.score_hypotheses(rotations, translations, torch.ones_like(valid), src32,
                                                               tgt32, 0.1)),
        "hypothesize_ms": timed(lambda: R.hypothesize(src, tgt, n_hypotheses, 3, EDGE_RATIO, 0)),
        "ransac_register_ms": timed(lambda: ransac_register(src, tgt, pairs, n_hypotheses, 3, 0.1, EDGE_RATIO)),
    }


def ab_times() -> dict[str, float]:
    """Min wall times (ms, one torch thread) for before/after comparisons of issue 19's matching, RANSAC and KPConv
    refactor: run alternately on two checkouts (``PYTHONPATH=/tmp/base python bench/bench_registration.py --ab A``,
    then ``python bench/bench_registration.py --ab B``). Cases: default ``register()`` on three real pairs, mutual
    L2 matching 5000 × 5000 × 33, ``ransac_register`` (3000 matches, half outliers, 10k hypotheses), KPConv
    M2k_H39_C512 forward + backward (bench_kpconv), the FPFH odometry front-end's ``motion()`` on the kitti00 pair."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from bench_kpconv import make_inputs
    from test_register import PAIRS

    from kdd_warp import match_descriptors, ransac_register, register
    from kdd_warp.odometry.config import OdometryConfig
    from kdd_warp.odometry.frontend import FPFHFrontEnd
    from kdd_warp.ops.kpconv import kpconv
    from kdd_warp.structures.sweep import SweepClouds

    torch.set_num_threads(1)
    out = {}
    for name in ("small_gicp_pair", "kitti00_pair", "libpointmatcher_car_pair"):
        src, tgt = (torch.from_numpy(c) for c in PAIRS[name][0](DATA.parent / name)[:2])
        out[f"register_{name}"] = min(_wall_times(lambda s=src, t=tgt: register(s, t), 3))
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(5000, 33, generator=g), torch.randn(5000, 33, generator=g)
    out["match_5k_33"] = min(_wall_times(lambda: match_descriptors(a, b), 5))
    src = torch.rand(3000, 3, generator=g, dtype=torch.float64) * 20
    pairs = torch.arange(3000)[:, None].repeat(1, 2)
    pairs[::2, 1] = torch.randint(0, 3000, (1500,), generator=g)
    out["ransac_3k_10k"] = min(_wall_times(lambda: ransac_register(src, src + 0.5, pairs, 10_000, 3, 0.1, 0.8), 5))
    q, s, neighbors, features, kernel, weights, sigma = make_inputs("M2k_H39_C512", "cpu")

    def kpconv_step():
        f, w = features.detach().requires_grad_(), weights.detach().requires_grad_()
        kpconv(q, s, neighbors, f, kernel, w, sigma, "valid").sum().backward()

    out["kpconv_M2k_fwd_bwd"] = min(_wall_times(kpconv_step, 3))
    sweeps = [torch.from_numpy(np.ascontiguousarray(c)).float() for c in PAIRS["kitti00_pair"][0](DATA.parent /
                                                                                                 "kitti00_pair")[1::-1]]

    def front_end_motion():
        front_end = FPFHFrontEnd(OdometryConfig(mode="fpfh"))
        for p in sweeps:
            front_end.observe(SweepClouds(p, p, p))
        front_end.motion()

    out["frontend_fpfh_kitti"] = min(_wall_times(front_end_motion, 3))
    return {k: round(v * 1e3, 1) for k, v in out.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--open3d-one-thread", action="store_true", help="print Open3D medians as JSON")
    parser.add_argument("--cuda", action="store_true", help="time RANSAC scoring on CUDA")
    parser.add_argument("--ab", metavar="LABEL", help="print LABEL and the before/after min times (ab_times)")
    args = parser.parse_args()
    if args.ab:
        print(args.ab, json.dumps(ab_times()), flush=True)
    if args.open3d_one_thread:
        runs = open3d_runs(*open3d_inputs())
        print(json.dumps({op: statistics.median(_wall_times(fn, ROUNDS)) for op, fn in runs.items()}))
    if args.cuda:
        print(json.dumps(cuda_scoring(), indent=1))


if __name__ == "__main__":
    main()
