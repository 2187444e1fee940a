"""Where each op of the GPU benchmark suite spends its time: its kernels, host syncs, copies and launches per call.

    python bench/gpu/profile_ops.py [--only NAME ...] [--calls 5]

Builds ``bench/gpu_suite.py``'s cases, warms each up, then runs it ``--calls`` times under ``torch.profiler`` and
prints, per call: the wall milliseconds (synchronised), the GPU busy time and the tables of
:func:`profiling.print_tables`. Wall far above GPU busy means the op is host-bound (launches, allocations, reads).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from profiling import print_tables, profiled

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import gpu_suite  # noqa: E402


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--only", nargs="*", default=None, help="the cases whose name contains one of these")
    ap.add_argument("--calls", type=int, default=5)
    ap.add_argument("--kernels", type=int, default=8, help="kernels listed per case")
    ap.add_argument("--device", default="cuda", help="cpu: a check of this script before spending GPU time")
    args = ap.parse_args(argv)
    gpu_suite.DEVICE = args.device
    for register in gpu_suite.REGISTRARS:
        register()
    for case in gpu_suite.CASES:
        if args.only and not any(part in case.name for part in args.only):
            continue
        inputs = case.make(0)
        for _ in range(3):
            case.run(*inputs)

        def work(case=case, inputs=inputs):
            for _ in range(args.calls):
                case.run(*inputs)

        prof, seconds = profiled(work)
        print(f"== {case.name} {case.size}: {1e3 * seconds / args.calls:.3f} ms wall a call (profiled)")
        print_tables(prof, args.calls, "call", kernels=args.kernels, calls=6)
        if args.device != "cpu":
            torch.cuda.empty_cache()


if __name__ == "__main__":
    main()
