"""Aggregate throughput of :class:`~kdd_warp.BatchOdometry`: K drives on one device stepping together.

For each K (default 1, 2, 4, 8, 16) a batch of K drives registers ``--frames`` distorted synthetic sweeps each (with
timestamps); the first ``--warmup`` steps (kernel loading, the first motion, the bootstrap) are not timed, and the
steady steps' aggregate frames/s is ``K × steps / seconds``, the best of ``--rounds`` runs. Drive ``k`` drives
scene ``k mod 4`` from frame ``2·(k div 4)`` on (distinct sweeps, four scenes cast). Beside them: one
``KDDOdometry`` on drive 0's sweeps (the single path). Memory per drive: the maps' table bytes, and on CUDA the
peak device memory of the run over the K drives (the sweeps, uploaded first, not counted). On the CPU Warp's
kernels are single-threaded and torch runs one thread: the figures are per CPU core.

Then the projection for the 11 KITTI odometry training sequences on an 8-GPU node at each K's measured per-drive
rate (aggregate / K): list scheduling of the sequences over 8·K slots (a slot takes the next sequence when its drive
ends) and the static groups of ``kdd-warp odometry --ray --per-gpu K`` (K sequences a task, the longest first; a
task lasts as long as its longest sequence), beside one single ``KDDOdometry`` per card (today's Ray batch).
Conservative: a card with fewer than K drives left steps them at the K-drive rate.

With ``--processes P,…`` (CUDA): P processes share the card, each stepping its own batch of K drives (the K of
``--drives``), as ``kdd-warp odometry --ray --per-gpu K --tasks-per-gpu P`` packs them. Each process makes its sweeps
and warms up, then all time their steady steps together (a barrier); the aggregate is every process's frames over
the span from the first start to the last end.

Run: ``python bench/bench_batch_odometry.py --device cuda --modes icp,auto --json OUT.json`` (no Ray, no Open3D;
``auto``: the default mode).
"""

from __future__ import annotations

import argparse
import datetime
import heapq
import json
import multiprocessing
import platform
import time

import numpy as np
import torch
import warp as wp

from kdd_warp import BatchOdometry, KDDOdometry, OdometryConfig
from kdd_warp.batch import group_sequences
from kdd_warp.datasets.synthetic import SyntheticScene, simulate_scan
from kdd_warp.structures import batch_voxel_map

KITTI_LENGTHS = (4541, 1101, 4661, 801, 271, 2761, 1101, 1101, 4071, 1591, 1201)  # sequences 00-10
SCENES = 4
GPUS = 8


def drives(n_drives: int, frames: int, n_azimuth: int, device: str) -> list[list[tuple[torch.Tensor, torch.Tensor]]]:
    """``n_drives`` sweep lists of ``frames`` (points, timestamps) on ``device``."""
    per_scene = frames + 2 * ((n_drives - 1) // SCENES)
    scans = []
    for seed in range(min(n_drives, SCENES)):
        scene = SyntheticScene(seed=seed + 1, n_frames=per_scene, speed=10.0, rate_hz=10.0)
        world = scene.trajectory.poses(scene.frame_time(np.arange(per_scene)))
        scans.append([simulate_scan(scene, world[i], scene.sweep_poses(i, n_azimuth), n_azimuth, 0.01, seed=i)
                      for i in range(per_scene)])
    out = []
    for k in range(n_drives):
        first = 2 * (k // SCENES)
        out.append([(torch.as_tensor(f.points, device=device), torch.as_tensor(f.timestamps, device=device))
                    for f in scans[k % SCENES][first:first + frames]])
    return out


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def table_bytes(odometry: KDDOdometry) -> int:
    m = odometry.map
    return m.capacity * (40 + 12 * m.max_points_per_voxel)


def run_batch(config: OdometryConfig, sweeps: list, warmup: int, device: str) -> dict:
    k = len(sweeps)
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
    batch = BatchOdometry(config, k, device=device)
    steps = len(sweeps[0])
    for step in range(steps):
        if step == warmup:
            sync(device)
            start = time.perf_counter()
        batch.register_frames([s[step][0] for s in sweeps], [s[step][1] for s in sweeps])
    sync(device)
    seconds = time.perf_counter() - start
    row = {"drives": k, "fps": k * (steps - warmup) / seconds, "step_ms": 1e3 * seconds / (steps - warmup),
           "map_table_bytes_per_drive": float(np.mean([table_bytes(d) for d in batch.drives])),
           "lost": sum(r.lost for d in batch.drives for r in d.frames),
           "errors": sum(e is not None for e in batch.errors)}
    if device.startswith("cuda"):
        row["peak_bytes_per_drive"] = (torch.cuda.max_memory_allocated() - base) / k
    return row


def process_steps(mode: str, k: int, frames: int, warmup: int, azimuth: int, device: str, barrier, results) -> None:
    """One of several processes on the card: its batch of ``k`` drives, timed after the barrier; puts
    ``(frames timed, start, end)`` (``time.perf_counter``: one monotonic clock for every process) on ``results``."""
    torch.set_num_threads(1)
    sweeps = drives(k, frames, azimuth, device)
    batch = BatchOdometry(OdometryConfig(mode=mode), k, device=device)
    for step in range(frames):
        if step == warmup:
            sync(device)
            barrier.wait()
            start = time.perf_counter()
        batch.register_frames([s[step][0] for s in sweeps], [s[step][1] for s in sweeps])
    sync(device)
    results.put((k * (frames - warmup), start, time.perf_counter()))


def run_processes(mode: str, processes: int, k: int, frames: int, warmup: int, azimuth: int, device: str) -> dict:
    """``processes`` processes of ``k`` drives each on ``device``: their aggregate frames/s."""
    context = multiprocessing.get_context("spawn")
    barrier, results = context.Barrier(processes), context.Queue()
    workers = [context.Process(target=process_steps, args=(mode, k, frames, warmup, azimuth, device, barrier, results))
               for _ in range(processes)]
    for w in workers:
        w.start()
    timed = [results.get(timeout=600) for _ in workers]
    for w in workers:
        w.join()
    span = max(end for _, _, end in timed) - min(start for _, start, _ in timed)
    return {"processes": processes, "drives": k, "fps": sum(n for n, _, _ in timed) / span,
            "per_process_fps": [n / (end - start) for n, start, end in timed]}


def run_single(config: OdometryConfig, sweeps: list, warmup: int, device: str) -> float:
    odometry = KDDOdometry(config, device)
    for step, (points, stamps) in enumerate(sweeps):
        if step == warmup:
            sync(device)
            start = time.perf_counter()
        odometry.register_frame(points, stamps)
    sync(device)
    return (len(sweeps) - warmup) / (time.perf_counter() - start)


def list_schedule(lengths, slots: int, fps: float) -> float:
    """Wall seconds of the sequences ``lengths`` (sweeps) over ``slots`` drives each stepping at ``fps``: a free slot
    takes the longest sequence left."""
    loads = [0.0] * slots
    for n in sorted(lengths, reverse=True):
        heapq.heapreplace(loads, loads[0] + n)
    return max(loads) / fps


def static_groups(lengths, k: int, gpus: int, fps: float) -> float:
    """Wall seconds of ``--per-gpu k`` tasks (groups of :func:`kdd_warp.batch.group_sequences`) over ``gpus``
    cards: a task lasts its longest sequence at ``fps`` per drive; a free card takes the longest task left."""
    tasks = sorted((max(lengths[i] for i in g) for g in group_sequences(lengths, k)), reverse=True)
    return list_schedule(tasks, gpus, fps)


def projection(rows: list[dict], single_fps: float) -> list[dict]:
    """Per K: the KITTI sequences' wall time on ``GPUS`` cards, beside one single ``KDDOdometry`` per card."""
    one_per_card = list_schedule(KITTI_LENGTHS, GPUS, single_fps)
    out = []
    for r in rows:
        rate = r["fps"] / r["drives"]
        listed = list_schedule(KITTI_LENGTHS, GPUS * r["drives"], rate)
        out.append({"drives_per_card": r["drives"], "per_drive_fps": rate, "list_scheduling_s": listed,
                    "ray_groups_s": static_groups(KITTI_LENGTHS, r["drives"], GPUS, rate),
                    "one_drive_per_card_s": one_per_card, "speedup": one_per_card / listed})
    return out


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else the platform's processor string."""
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        return f"{names[0]} ({len(names)} cores)" if names else platform.processor()
    except OSError:
        return platform.processor()


def measure_processes(mode: str, processes: list[int], counts: list[int], args) -> list[dict]:
    """Each P processes × K drives on the card (printed as they come)."""
    rows = []
    for p in processes:
        for k in counts:
            row = run_processes(mode, p, k, args.frames, args.warmup, args.azimuth, args.device)
            rows.append(row)
            print(f"P={p:2d} processes x K={k:3d}: {row['fps']:8.1f} frames/s aggregate (per process "
                  + ", ".join(f"{f:.0f}" for f in row["per_process_fps"]) + ")")
    return rows


def measure(mode: str, sweeps: list, counts: list[int], warmup: int, rounds: int, device: str) -> dict:
    """One mode's figures: the single path, each K's best round, the projection (printed as they come)."""
    config = OdometryConfig(mode=mode)
    single = max(run_single(config, sweeps[0], warmup, device) for _ in range(rounds))
    print(f"mode {mode}: single KDDOdometry {single:.1f} frames/s")
    rows = []
    for k in counts:
        row = max((run_batch(config, sweeps[:k], warmup, device) for _ in range(rounds)), key=lambda r: r["fps"])
        rows.append(row)
        memory = f", peak {row['peak_bytes_per_drive'] / 2**20:.0f} MiB" if "peak_bytes_per_drive" in row else ""
        print(f"K={k:3d}: {row['fps']:8.1f} frames/s aggregate, {row['step_ms']:7.1f} ms/step, map table "
              f"{row['map_table_bytes_per_drive'] / 2**20:.1f} MiB{memory} per drive")
    projected = projection(rows, single)
    for p in projected:
        print(f"KITTI 00-10 on {GPUS} cards, K={p['drives_per_card']:2d}: list scheduling "
              f"{p['list_scheduling_s']:7.0f} s, --per-gpu groups {p['ray_groups_s']:7.0f} s, one drive per card "
              f"{p['one_drive_per_card_s']:7.0f} s")
    return {"single_fps": single, "batches": rows, "kitti_projection": projected}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--drives", default="1,2,4,8,16")
    parser.add_argument("--modes", default="icp", help="odometry modes, comma-separated (icp, fpfh, tckdd, auto)")
    parser.add_argument("--frames", type=int, default=16)
    parser.add_argument("--warmup", type=int, default=6)
    parser.add_argument("--azimuth", type=int, default=2000, help="azimuth columns per sweep (2000: ~125 k points)")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--processes", help="P,… processes sharing the card, K drives each (instead of the K table)")
    parser.add_argument("--rows-per-thread", type=int, help="the batched system's rows per CUDA thread (default: "
                        "kdd_warp.structures.batch_voxel_map.ROWS_PER_THREAD)")
    args = parser.parse_args()
    if args.rows_per_thread:
        batch_voxel_map.ROWS_PER_THREAD = args.rows_per_thread
    torch.set_num_threads(1)
    counts = [int(k) for k in args.drives.split(",")]
    if args.processes:
        result = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                  "device": args.device, "frames": args.frames, "warmup": args.warmup, "modes": {}}
        for mode in args.modes.split(","):
            result["modes"][mode] = measure_processes(mode, [int(p) for p in args.processes.split(",")], counts, args)
            if args.json:
                with open(args.json, "w") as f:
                    json.dump(result, f, indent=2)
        return
    sweeps = drives(max(counts), args.frames, args.azimuth, args.device)
    points = float(np.mean([p.shape[0] for s in sweeps for p, _ in s]))
    print(f"{args.device}: {points:.0f} points per sweep, {args.frames} steps ({args.warmup} not timed)")
    device_name = torch.cuda.get_device_name() if args.device.startswith("cuda") else cpu_name()
    result = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              "device": args.device, "device_name": device_name, "torch": torch.__version__, "warp": wp.__version__,
              "rows_per_thread": getattr(batch_voxel_map, "ROWS_PER_THREAD", None),  # None: an older tree
              "points_per_sweep": points, "frames": args.frames, "warmup": args.warmup, "modes": {}}
    for mode in args.modes.split(","):
        result["modes"][mode] = measure(mode, sweeps, counts, args.warmup, args.rounds, args.device)
        if args.json:  # written after each mode: a run cut short keeps what it measured
            with open(args.json, "w") as f:
                json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
