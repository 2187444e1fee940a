"""Batch odometry throughput: frames/s over a batch of sequences, serial vs a local Ray with 1 and 2 workers.

Four generated sequences of 40 sweeps (1000 azimuth columns × 64 beams, ~60 k points, 10 m/s), ``mode: icp``. Each
system is the real CLI in a fresh process, as a user runs it: ``singles`` = one ``kdd-warp odometry PATH`` per
sequence, one after the other; ``serial`` = ``kdd-warp odometry P1 .. P4`` (one process, no Ray); ``ray_1``/``ray_2``
= the same with ``--workers 1``/``--workers 2``. Systems alternate, ``ROUNDS`` rounds, so machine load hits all alike.
Two figures per run: end to end (process start, imports, Ray start, Warp module load in every worker) and the batch
alone (``batch.json``'s ``fps``: from the first task submitted to the last table written).

Run: ``pytest bench/bench_batch.py -s`` (prints the table with ratios to ``serial``).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time

import pytest

from kdd_warp.datasets.synthetic import generate_sequence
from kdd_warp.odometry.config import OdometryConfig

N_SEQUENCES, N_FRAMES, N_AZIMUTH, ROUNDS = 4, 40, 1000, 3
SYSTEMS = {"singles": None, "serial": [], "ray_1": ["--workers", "1"], "ray_2": ["--workers", "2"]}
ROWS: dict[str, list[dict]] = {}


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    root = tmp_path_factory.mktemp("batch")
    paths = [str(generate_sequence(root / f"drive{i}", N_FRAMES, seed=i, n_azimuth=N_AZIMUTH))
             for i in range(N_SEQUENCES)]
    config = root / "icp.yaml"
    OdometryConfig(mode="icp").save_yaml(config)
    return root, paths, str(config)


def _cli(*args: str) -> None:
    done = subprocess.run([sys.executable, "-m", "kdd_warp.cli", "odometry", *args, "--no-progress"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr[-3000:]


def run(system: str, root, paths: list[str], config: str) -> dict:
    out = root / f"out_{system}_{time.monotonic_ns()}"
    start = time.perf_counter()
    if SYSTEMS[system] is None:
        for p in paths:
            _cli(p, "--config", config, "--out", str(out / p.rsplit("/", 1)[-1]))
        wall = time.perf_counter() - start
        return {"end_to_end": N_SEQUENCES * N_FRAMES / wall, "batch": None, "load": os.getloadavg()[0]}
    _cli(*paths, "--config", config, "--out", str(out), *SYSTEMS[system])
    wall = time.perf_counter() - start
    table = json.loads((out / "latest" / "batch.json").read_text())
    assert table["ok"] == N_SEQUENCES and table["frames"] == N_SEQUENCES * N_FRAMES
    return {"end_to_end": table["frames"] / wall, "batch": table["fps"], "load": os.getloadavg()[0]}


def report() -> None:
    fps = {s: {k: statistics.median(r[k] for r in ROWS[s]) if ROWS[s][0][k] is not None else None
               for k in ("end_to_end", "batch")} for s in SYSTEMS}
    print(f"\n{N_SEQUENCES} sequences x {N_FRAMES} frames, {N_AZIMUTH} columns, mode icp; median of {ROUNDS} rounds")
    print("| system | frames/s end to end | / serial | frames/s batch | / serial |")
    print("|---|---|---|---|---|")
    for s, f in fps.items():
        batch = f"{f['batch']:.2f} | {f['batch'] / fps['serial']['batch']:.2f}" if f["batch"] else "- | -"
        print(f"| {s} | {f['end_to_end']:.2f} | {f['end_to_end'] / fps['serial']['end_to_end']:.2f} | {batch} |")
    print("rounds (end to end, batch, 1-min load average):",
          {s: [(round(r["end_to_end"], 2), r["batch"] and round(r["batch"], 2), r["load"]) for r in rows]
           for s, rows in ROWS.items()})


@pytest.mark.parametrize("round_system", [(k, s) for k in range(ROUNDS) for s in SYSTEMS],
                         ids=[f"{k}-{s}" for k in range(ROUNDS) for s in SYSTEMS])
def test_batch(benchmark, batch, round_system):
    _, system = round_system
    benchmark.group = f"batch-{system}"
    ROWS.setdefault(system, []).append(benchmark.pedantic(run, args=(system, *batch), rounds=1, iterations=1))
    if all(len(ROWS.get(s, [])) == ROUNDS for s in SYSTEMS):
        report()
