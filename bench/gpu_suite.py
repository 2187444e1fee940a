"""GPU timings of every kdd_warp op at realistic sizes, with the hardware floor beside each figure.

Run on a CUDA machine: ``python bench/gpu_suite.py [--only NAME ...] [--json out.json]``. Each case is
timed with CUDA events after a warm-up, as the median over repeats, cycling through several input sets
so caches do not flatter; the baseline (torch) of a case runs in the same process on the same card.
The floor is max(bytes moved / bandwidth, flops / peak) with the card's nominal figures.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

DEVICE = "cuda"  # ``--smoke`` runs every case once on the CPU (a check before spending GPU time)
# nominal H100 SXM figures (H200: 4.8 TB/s); refined from the device name at start
BANDWIDTH = {"H100": 3.35e12, "H200": 4.8e12}
FP32_PEAK = 67e12


@dataclass
class Case:
    name: str
    size: str
    make: Callable[[int], tuple]  # seed -> inputs
    run: Callable[..., object]
    bytes_moved: float = 0.0
    flops: float = 0.0
    items: float = 0.0  # for throughput (items / s)
    unit: str = "pts"
    baseline: Callable[..., object] | None = None
    baseline_name: str = ""
    extra: dict = field(default_factory=dict)


def time_ms(fn: Callable[..., object], inputs: list[tuple], repeats: int = 20, warmup: int = 3) -> float:
    if DEVICE == "cpu":
        start = time.perf_counter()
        fn(*inputs[0])
        return (time.perf_counter() - start) * 1e3
    for i in range(warmup):
        fn(*inputs[i % len(inputs)])
    torch.cuda.synchronize()
    times = []
    for i in range(repeats):
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        fn(*inputs[i % len(inputs)])
        end.record()
        end.synchronize()
        times.append(start.elapsed_time(end))
    return statistics.median(times)


CASES: list[Case] = []


def case(**kwargs):
    CASES.append(Case(**kwargs))


def register_neighbors():
    from clouds import slab

    import kdd_warp

    def brute_radius(q, s, radius, h, chunk=4096):
        """cdist + topk over row chunks: the usual torch alternative."""
        out = []
        for i in range(0, len(q), chunk):
            d = torch.cdist(q[i : i + chunk], s)
            vals, idx = d.topk(h, dim=1, largest=False)
            out.append(torch.where(vals <= radius, idx, len(s)))
        return torch.cat(out)

    for n in (100_000, 1_000_000):
        def make(seed, n=n):
            p = torch.from_numpy(slab(n, seed)).to(DEVICE)
            return (p,)

        case(
            name="radius_neighbors", size=f"{n // 1000}k, r=0.6, H=32", make=make,
            run=lambda p: kdd_warp.radius_neighbors(p, p, 0.6, 32),
            bytes_moved=n * (12 + 32 * 8) + 30 * n * 12, items=n,
            baseline=(lambda p: brute_radius(p, p, 0.6, 32)) if n <= 100_000 else
            (lambda p: brute_radius(p[:16384], p, 0.6, 32)),
            baseline_name="torch cdist+topk" + ("" if n <= 100_000 else " (16k queries, x n/16k)"),
            extra={"baseline_scale": 1.0 if n <= 100_000 else n / 16384},
        )
        case(
            name="knn", size=f"{n // 1000}k, k=16", make=make,
            run=lambda p: kdd_warp.knn(p, p, 16),
            bytes_moved=n * (12 + 16 * 12) + 30 * n * 12, items=n, **knn_anchor(n),
        )
        case(
            name="grid_subsample", size=f"{n // 1000}k, v=0.3 barycenter", make=make,
            run=lambda p: kdd_warp.grid_subsample(p, 0.3), bytes_moved=n * (12 * 3 + 8 * 4), items=n,
        )


def knn_anchor(n: int, queries: int = 16384) -> dict:
    """The kNN case's baseline over ``n`` points: KeOps ``argKmin`` (brute force, tiled on the fly; beyond 100 k
    points on ``queries`` of them, scaled by ``n / queries``) where pykeops is installed and compiles, else none."""
    try:
        from pykeops.torch import LazyTensor

        def keops_knn(q, p, k=16):
            d2 = ((LazyTensor(q[:, None, :]) - LazyTensor(p[None, :, :])) ** 2).sum(-1)
            return d2.argKmin(k, dim=1)

        probe = torch.rand(64, 3, device=DEVICE)
        keops_knn(probe, probe)  # compiles the formula once, here
        if n <= 100_000:
            return {"baseline": lambda p: keops_knn(p, p), "baseline_name": "KeOps argKmin"}
        return {"baseline": lambda p: keops_knn(p[:queries], p), "extra": {"baseline_scale": n / queries},
                "baseline_name": f"KeOps argKmin ({queries // 1024}k queries, x n/{queries // 1024}k)"}
    except Exception as e:  # no pykeops, or no compiler for it: the case runs without an anchor
        print(f"knn anchor: KeOps unavailable ({type(e).__name__}: {str(e)[:120]})")
        return {}


def register_kpconv():
    from kpconv_reference import kpconv_reference

    import kdd_warp

    for m, h, c_in, c_out in ((30_000, 34, 64, 64), (2_000, 39, 512, 512)):
        def make(seed, m=m, h=h, c_in=c_in, c_out=c_out):
            g = torch.Generator(device=DEVICE).manual_seed(seed)
            pts = torch.rand(m, 3, device=DEVICE, generator=g) * (m / 30.0) ** (1 / 3)
            nb = kdd_warp.radius_neighbors(pts, pts, 0.12, h)
            feats = torch.randn(m, c_in, device=DEVICE, generator=g).requires_grad_()
            kp = torch.randn(15, 3, device=DEVICE, generator=g) * 0.05
            w = (torch.randn(15, c_in, c_out, device=DEVICE, generator=g) * 0.05).requires_grad_()
            return pts, nb, feats, kp, w

        def fwd_bwd(op):
            def run(pts, nb, feats, kp, w):
                op(pts, pts, nb, feats, kp, w, 0.08).sum().backward()
            return run

        k_flops = 2 * m * 15 * c_in * c_out * 3  # matmul forward + two backward products
        case(
            name="kpconv fwd+bwd", size=f"M={m // 1000}k H={h} K=15 {c_in}->{c_out}", make=make,
            run=fwd_bwd(kdd_warp.kpconv), flops=k_flops,
            bytes_moved=3 * m * h * (8 + c_in * 4) + 2 * m * 15 * c_in * 4, items=m,
            baseline=fwd_bwd(kpconv_reference), baseline_name="torch gather reference",
            extra={"peak_memory": True},
        )


def register_registration():
    import kdd_warp
    from kdd_warp.ops import ransac
    from kdd_warp.se3 import se3_exp

    def make_scan(seed):
        from clouds import lidar_scan

        return (torch.from_numpy(lidar_scan(seed)).to(DEVICE),)

    case(name="estimate_normals", size="120k, k=16", make=make_scan,
         run=lambda p: kdd_warp.estimate_normals(p, k=16), bytes_moved=120_000 * (12 + 16 * 20), items=120_000)

    def make_fpfh(seed):
        (p,) = make_scan(seed)
        sub = kdd_warp.grid_subsample(p, 0.3)[0]
        return sub, kdd_warp.estimate_normals(sub, k=16).normals

    case(name="fpfh", size="v=0.3 subsample, r=1.5, 100 nn", make=make_fpfh,
         run=lambda p, n: kdd_warp.fpfh(p, n, 1.5, 100), bytes_moved=20_000 * 100 * 24, items=20_000)

    def make_desc(seed):
        g = torch.Generator(device=DEVICE).manual_seed(seed)
        a = torch.nn.functional.normalize(torch.randn(50_000, 32, device=DEVICE, generator=g), dim=1)
        b = torch.nn.functional.normalize(torch.randn(50_000, 32, device=DEVICE, generator=g), dim=1)
        return a, b

    case(name="match_descriptors", size="50k x 50k, 32-d, mutual", make=make_desc,
         run=lambda a, b: kdd_warp.match_descriptors(a, b), flops=2 * 2 * 50_000**2 * 32, items=50_000)

    def make_hyp(seed, n_corr=5000, n_hyp=100_000):
        g = torch.Generator(device=DEVICE).manual_seed(seed)
        src = torch.rand(n_corr, 3, device=DEVICE, generator=g, dtype=torch.float64) * 20
        tgt = src + 0.02 * torch.randn(n_corr, 3, device=DEVICE, generator=g, dtype=torch.float64)
        _, rot, trans, valid = ransac.hypothesize(src, tgt, n_hyp, 3, 0.8, seed)
        return rot, trans, valid, src.float(), tgt.float()

    case(name="ransac scoring", size="100k hypotheses x 5k corr.", make=make_hyp,
         run=lambda r, t, v, s, q: ransac.score_hypotheses(r, t, v, s, q, 0.1),
         flops=100_000 * 5000 * 20, bytes_moved=5000 * 24 + 100_000 * 100, items=100_000 * 5000, unit="pairs")

    def make_icp(seed):
        (p,) = make_scan(seed)
        return p, p + 0.01, kdd_warp.estimate_normals(p, k=16).normals

    def make_icp_pair(seed):
        (p,) = make_scan(seed)
        sub = kdd_warp.grid_subsample(p, 0.25)[0]
        moved = sub @ torch.tensor(se3_exp([0.2, -0.1, 0.02, 0.0, 0.0, 0.02])[:3, :3], device=DEVICE).float().T
        return moved.contiguous(), sub, kdd_warp.estimate_normals(sub, k=16).normals

    case(name="icp", size="v=0.25 scan pair, r=1, 13 it, plane", make=make_icp_pair,
         run=lambda s, t, n: kdd_warp.icp(s, t, None, 1.0, 10.0, 13, 1e-12, n), items=13 * 20_000, unit="pts·it")

    T = __import__("numpy").eye(4)
    case(name="icp_normal_equations", size="120k pairs, point-to-plane", make=make_icp,
         run=lambda p, q, n: kdd_warp.icp_normal_equations(p, q, T, 0.3, n),
         bytes_moved=120_000 * 36, flops=120_000 * 120, items=120_000)


REGISTRARS = [register_neighbors, register_kpconv, register_registration]


def odometry_rate(mode: str, device: str = "cuda", n_frames: int = 30, n_azimuth: int = 2000) -> dict:
    """``register_frame`` frames/s of one front-end ``mode`` on one synthetic 64-beam sequence (10 m/s, 10 Hz).

    The scans sit on ``device`` before timing; 3 frames warm up (module load), then the whole sequence is timed
    with a synchronise at the end; drift is the end-pose error against the generator's poses.
    """
    import numpy as np

    from kdd_warp.odometry.config import OdometryConfig
    from kdd_warp.odometry.pipeline import KDDOdometry

    scans, gt = odometry_sequence(device, n_frames, n_azimuth)
    odo = KDDOdometry(OdometryConfig(mode=mode), device=device)  # "tckdd": the shipped weights
    for points in scans[:3]:
        odo.register_frame(points)
    odo.reset()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    start = time.perf_counter()
    for points in scans:
        odo.register_frame(points)
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    seconds = time.perf_counter() - start
    error = np.linalg.norm(odo.poses[-1][:3, 3] - gt[-1][:3, 3])
    stages = {k: 1e3 * float(np.median([f.timings.get(k, 0.0) for f in odo.frames]))
              for k in ("preprocess", "front_end", "icp", "update")}
    r = {"mode": mode, "frames": n_frames, "points": int(sum(len(p) for p in scans) / n_frames),
         "fps": n_frames / seconds, "end_error_m": float(error), "stage_ms": stages,
         "iterations": float(np.mean([f.iterations for f in odo.frames])),
         "path_m": float(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())}
    split = ", ".join(f"{k} {v:.2f}" for k, v in stages.items())
    print(f"odometry {mode:6s} {r['points']} pts/frame: {r['fps']:7.1f} frames/s, "
          f"end error {r['end_error_m']:.3f} m over {r['path_m']:.1f} m; median ms: {split}; "
          f"{r['iterations']:.1f} GN iterations/frame")
    return r


@functools.cache
def odometry_sequence(device: str, n_frames: int, n_azimuth: int) -> tuple[list[torch.Tensor], object]:
    """The scans (on ``device``, ray-cast there too) and ground-truth poses of the odometry section."""
    import numpy as np

    from kdd_warp.datasets.synthetic import SyntheticScene, simulate_scan

    scene = SyntheticScene(seed=2, n_frames=n_frames, speed=10.0, rate_hz=10.0)
    world = scene.trajectory.poses(scene.frame_time(np.arange(n_frames)))
    scans = [torch.from_numpy(simulate_scan(scene, world[i], None, n_azimuth, 0.01, seed=i, device=device).points)
             .to(device) for i in range(n_frames)]
    return scans, np.linalg.inv(world[0]) @ world


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--only", nargs="*", default=None, help="run the cases whose name contains one of these")
    ap.add_argument("--json", default=None, help="write the table as JSON here")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--no-odometry", action="store_true", help="skip the odometry frames/s section")
    ap.add_argument("--odometry-frames", type=int, default=30, help="frames of the odometry sequence")
    ap.add_argument("--smoke", action="store_true", help="run each case once on the CPU, small odometry")
    args = ap.parse_args(argv)
    global DEVICE
    DEVICE = "cpu" if args.smoke else "cuda"
    name = "cpu (smoke run)" if args.smoke else torch.cuda.get_device_name()
    bandwidth = next((v for k, v in BANDWIDTH.items() if k in name), BANDWIDTH["H100"])
    for register in REGISTRARS:
        register()
    rows = []
    print(f"device: {name}; torch {torch.__version__}; warp {__import__('warp').__version__}")
    print(f"{'op':22s} {'size':34s} {'ms':>9s} {'floor ms':>9s} {'x floor':>8s} {'Mitems/s':>9s}  baseline")
    results = {"device": name, "rows": rows, "odometry": [], "errors": []}

    def save() -> None:  # after every case, so a run cut short keeps what it measured
        if args.json:
            Path(args.json).write_text(json.dumps(results, indent=2))

    for c in CASES:
        if args.only and not any(part in c.name for part in args.only):
            continue
        try:
            rows.append(run_case(c, args.repeats, bandwidth))
        except Exception as e:  # one broken case must not cost the others' figures
            print(f"{c.name:22s} {c.size:34s} FAILED: {type(e).__name__}: {e}")
            results["errors"].append({"op": c.name, "size": c.size, "error": f"{type(e).__name__}: {e}"})
        if DEVICE != "cpu":
            torch.cuda.empty_cache()
        save()
    if not args.no_odometry:
        sequence = (4, 500) if args.smoke else (args.odometry_frames,)
        for mode in ("icp", "fpfh", "tckdd"):
            try:
                results["odometry"].append(odometry_rate(mode, DEVICE, *sequence))
            except Exception as e:
                print(f"odometry {mode:6s} FAILED: {type(e).__name__}: {e}")
                results["errors"].append({"op": f"odometry {mode}", "error": f"{type(e).__name__}: {e}"})
            save()
    if results["errors"]:
        sys.exit(f"{len(results['errors'])} case(s) failed")


def run_case(c: Case, repeats: int, bandwidth: float) -> dict:
    """Time one case (and its baseline, peak memory where asked); print its line; return its row."""
    inputs = [c.make(seed) for seed in range(3)]
    ms = time_ms(c.run, inputs, repeats)
    row_mem = {}
    if c.extra.get("peak_memory") and DEVICE != "cpu":
        for label, fn in (("ours", c.run), ("baseline", c.baseline)):
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            before = torch.cuda.memory_allocated()
            fn(*inputs[0])
            torch.cuda.synchronize()
            row_mem[label] = (torch.cuda.max_memory_allocated() - before) / 2**20
        print(f"  peak memory above inputs: ours {row_mem['ours']:.0f} MiB, "
              f"baseline {row_mem['baseline']:.0f} MiB (x{row_mem['baseline'] / max(row_mem['ours'], 1e-9):.1f})")
    floor = max(c.bytes_moved / bandwidth, c.flops / FP32_PEAK) * 1e3
    row = {"op": c.name, "size": c.size, "ms": ms, "floor_ms": floor, "throughput": c.items / ms / 1e3}
    base = ""
    if c.baseline is not None and DEVICE != "cpu":
        bms = time_ms(c.baseline, inputs, max(3, repeats // 4), warmup=1) * c.extra.get("baseline_scale", 1)
        row.update(baseline=c.baseline_name, baseline_ms=bms, speedup=bms / ms)
        base = f"{c.baseline_name}: {bms:.2f} ms (x{bms / ms:.1f})"
    ratio = ms / floor if floor > 0 else math.nan
    print(f"{c.name:22s} {c.size:34s} {ms:9.3f} {floor:9.4f} {ratio:8.1f} {row['throughput']:9.1f}  {base}")
    if row_mem:
        row["peak_mib"] = row_mem
    return row


if __name__ == "__main__":
    main()
