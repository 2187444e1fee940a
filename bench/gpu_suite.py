"""GPU timings of every kdd_warp op at realistic sizes, with the hardware floor beside each figure.

Run on a CUDA machine: ``python bench/gpu_suite.py [--only NAME ...] [--json out.json]``. Each case is
timed with CUDA events after a warm-up, as the median over repeats, cycling through several input sets
so caches do not flatter; the baseline (torch) of a case runs in the same process on the same card.
The floor is max(bytes moved / bandwidth, flops / peak) with the card's nominal figures.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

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
            p = torch.from_numpy(slab(n, seed)).cuda()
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
            bytes_moved=n * (12 + 16 * 12) + 30 * n * 12, items=n,
        )
        case(
            name="grid_subsample", size=f"{n // 1000}k, v=0.3 barycenter", make=make,
            run=lambda p: kdd_warp.grid_subsample(p, 0.3), bytes_moved=n * (12 * 3 + 8 * 4), items=n,
        )


REGISTRARS = [register_neighbors]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--only", nargs="*", default=None, help="case names to run")
    ap.add_argument("--json", default=None, help="write the table as JSON here")
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args(argv)
    name = torch.cuda.get_device_name()
    bandwidth = next((v for k, v in BANDWIDTH.items() if k in name), BANDWIDTH["H100"])
    for register in REGISTRARS:
        register()
    rows = []
    print(f"device: {name}; torch {torch.__version__}; warp {__import__('warp').__version__}")
    print(f"{'op':22s} {'size':34s} {'ms':>9s} {'floor ms':>9s} {'x floor':>8s} {'Mitems/s':>9s}  baseline")
    for c in CASES:
        if args.only and c.name not in args.only:
            continue
        inputs = [c.make(seed) for seed in range(3)]
        ms = time_ms(c.run, inputs, args.repeats)
        floor = max(c.bytes_moved / bandwidth, c.flops / FP32_PEAK) * 1e3
        row = {"op": c.name, "size": c.size, "ms": ms, "floor_ms": floor, "throughput": c.items / ms / 1e3}
        base = ""
        if c.baseline is not None:
            bms = time_ms(c.baseline, inputs, max(3, args.repeats // 4), warmup=1) * c.extra.get("baseline_scale", 1)
            row.update(baseline=c.baseline_name, baseline_ms=bms, speedup=bms / ms)
            base = f"{c.baseline_name}: {bms:.2f} ms (x{bms / ms:.1f})"
        ratio = ms / floor if floor > 0 else math.nan
        print(f"{c.name:22s} {c.size:34s} {ms:9.3f} {floor:9.4f} {ratio:8.1f} {row['throughput']:9.1f}  {base}")
        rows.append(row)
        del inputs
        torch.cuda.empty_cache()
    if args.json:
        Path(args.json).write_text(json.dumps({"device": name, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
