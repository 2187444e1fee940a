"""The neighbour searches with their heaps in the thread against their heaps in the output rows, same run.

    python bench/gpu/neighbor_heaps.py [--device cuda] [--repeats 20]

Times ``radius_neighbors`` (r 0.6 m, H 32), ``knn`` (k 16) and ``estimate_normals`` (k 30 within 1 m, register()'s
ICP normals) on a generated 64-beam sweep and on 1 M uniform points, each the best of ``--repeats`` synchronised
calls, first with the thread-local heaps (``kernels.hashgrid.LOCAL_CAPACITIES``) and then with none (every row's
heap in the output, sorted by a torch sort afterwards on CUDA); prints both and their ratio, and checks that the
tables are equal.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch


def best_ms(work, repeats: int, sync) -> float:
    work()
    best = float("inf")
    for _ in range(repeats):
        sync()
        start = time.perf_counter()
        work()
        sync()
        best = min(best, time.perf_counter() - start)
    return 1e3 * best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    from kdd_warp.kernels import hashgrid
    from profile_sweep import sequence

    import kdd_warp

    sync = torch.cuda.synchronize if args.device.startswith("cuda") else (lambda: None)
    sweep = sequence(1, 2000, args.device)[0].float()
    cube = torch.from_numpy(np.random.default_rng(0).uniform(0, 100, (1_000_000, 3))).float().to(args.device)
    cases = {
        f"radius {sweep.shape[0] // 1000}k r 0.6 H 32": lambda: kdd_warp.radius_neighbors(sweep, sweep, 0.6, 32),
        f"knn {sweep.shape[0] // 1000}k k 16": lambda: kdd_warp.knn(sweep, sweep, 16),
        f"normals {sweep.shape[0] // 1000}k k 30 r 1": lambda: kdd_warp.estimate_normals(sweep, 1.0, 30),
        "radius 1M uniform r 1.2 H 32": lambda: kdd_warp.radius_neighbors(cube, cube, 1.2, 32),
        "knn 1M uniform k 16": lambda: kdd_warp.knn(cube, cube, 16),
    }
    capacities = hashgrid.LOCAL_CAPACITIES
    for name, work in cases.items():
        hashgrid.LOCAL_CAPACITIES = capacities
        local, local_ms = work(), best_ms(work, args.repeats, sync)
        hashgrid.LOCAL_CAPACITIES = ()
        rows, rows_ms = work(), best_ms(work, args.repeats, sync)
        hashgrid.LOCAL_CAPACITIES = capacities
        same = all(torch.equal(a, b) for a, b in zip(local, rows, strict=True)) if isinstance(local, tuple) \
            else torch.equal(local, rows)
        print(f"{args.device} {name:32s} heap in the thread {local_ms:8.3f} ms, in the rows {rows_ms:8.3f} ms: "
              f"{rows_ms / local_ms:5.2f}x, tables {'equal' if same else 'DIFFER'}")


if __name__ == "__main__":
    main()
