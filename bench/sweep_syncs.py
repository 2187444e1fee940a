"""Launches and host reads per odometry sweep: what keeps the per-sweep path from being one captured graph.

    python bench/sweep_syncs.py [--device cpu|cuda] [--mode icp] [--frames 24] [--azimuth 1000] [--drives K]

Runs ``KDDOdometry`` (or, with ``--drives K``, a ``BatchOdometry`` of K drives on the same sweeps, per step) over a
generated 64-beam sequence and counts, per sweep, the Warp kernel launches
(``wp.launch`` and replays of recorded launches), the graph launches (``wp.capture_launch``) and the device-to-host
reads (``Tensor.item``/``tolist``/``numpy``/``__bool__``/``__int__``/``__float__``, ``torch.nonzero``, a copy to the
CPU, one per ``kdd_warp._warp.to_host``, whose host copies are not counted again): on CUDA each read waits for the
device. Prints the median and range over the sweeps after the bootstrap, and the calls that read most. On the CPU
there is no wait, but the count is the same code path's, so it is the figure to drive down before a GPU call.
"""

from __future__ import annotations

import argparse
import statistics
import traceback
from collections import Counter
from pathlib import Path

import numpy as np
import torch
import warp as wp

READS = ("item", "tolist", "numpy", "__bool__", "__int__", "__float__")
ROOT = str(Path(__file__).resolve().parents[1])


class Counts:
    """Counters that the patched calls feed, with the package line that asked for each read."""

    def __init__(self):
        self.launches = 0
        self.graphs = 0
        self.reads = 0
        self.sites: Counter[str] = Counter()

    def read(self) -> None:
        self.reads += 1
        frame = next((f for f in reversed(traceback.extract_stack()[:-2]) if "kdd_warp" in f.filename
                      and "sweep_syncs" not in f.filename), None)
        if frame is not None:
            name = frame.filename.removeprefix(ROOT + "/")
            self.sites[f"{name}:{frame.lineno} {frame.name}"] += 1


def patch(counts: Counts) -> None:
    launch = wp.launch

    def counted_launch(*args, **kwargs):
        counts.launches += 1
        return launch(*args, **kwargs)

    wp.launch = counted_launch
    replay = wp.Launch.launch  # a recorded launch (record_cmd=True) replayed

    def counted_replay(self, *args, **kwargs):
        counts.launches += 1
        return replay(self, *args, **kwargs)

    wp.Launch.launch = counted_replay
    capture_launch = wp.capture_launch

    def counted_capture_launch(*args, **kwargs):
        counts.graphs += 1
        return capture_launch(*args, **kwargs)

    wp.capture_launch = counted_capture_launch
    for name in READS:
        original = getattr(torch.Tensor, name)

        def counted(self, *args, _original=original, **kwargs):
            if not getattr(self, "_host_copy", False):
                counts.read()
            return _original(self, *args, **kwargs)

        setattr(torch.Tensor, name, counted)
    nonzero, to = torch.nonzero, torch.Tensor.to

    def counted_nonzero(*args, **kwargs):
        counts.read()
        return nonzero(*args, **kwargs)

    def counted_to(self, *args, **kwargs):
        target = args[0] if args else kwargs.get("device")
        if self.device.type != "cpu" and str(target).startswith("cpu"):
            counts.read()
        return to(self, *args, **kwargs)

    torch.nonzero, torch.Tensor.to = counted_nonzero, counted_to
    from kdd_warp import _warp

    to_host = getattr(_warp, "to_host", None)  # an older tree (a baseline) has none
    if to_host is None:
        return

    def counted_to_host(*tensors):
        counts.read()
        copies = to_host(*tensors)
        for copy in copies:
            copy._host_copy = True
        return copies

    _warp.to_host = counted_to_host


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--mode", default="icp")
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--azimuth", type=int, default=1000)
    parser.add_argument("--drives", type=int, default=0, help="K > 0: a BatchOdometry of K drives, counts per step")
    args = parser.parse_args()
    from kdd_warp import BatchOdometry, KDDOdometry, OdometryConfig
    from kdd_warp.datasets import SyntheticScene, simulate_scan

    scene = SyntheticScene(seed=0, n_frames=args.frames)
    world = scene.trajectory.poses(scene.frame_time(np.arange(args.frames)))
    sweeps = [torch.from_numpy(simulate_scan(scene, world[i], None, args.azimuth, 0.01, seed=i).points).to(args.device)
              for i in range(args.frames)]
    config = OdometryConfig(mode=args.mode)
    if args.drives:
        batch = BatchOdometry(config, args.drives, device=args.device)
        register = lambda sweep: batch.register_frames([sweep] * args.drives)  # noqa: E731
    else:
        register = KDDOdometry(config, device=args.device).register_frame
    counts = Counts()
    patch(counts)
    per_sweep = []
    for i, sweep in enumerate(sweeps):
        before = (counts.launches, counts.reads, counts.graphs)
        if i == 5:
            counts.sites.clear()
        register(sweep)
        per_sweep.append((counts.launches - before[0], counts.reads - before[1], counts.graphs - before[2]))
    unit = "step" if args.drives else "sweep"
    steady = per_sweep[5:]  # after the bootstrap (frames 1-3) and the first scan-to-map sweep
    for what, k in (("Warp launches (outside graphs)", 0), ("graph launches", 2), ("host reads", 1)):
        values = [row[k] for row in steady]
        print(f"{what} per {unit}: median {statistics.median(values):g}, {min(values)}-{max(values)} "
              f"(frames 5-{args.frames - 1}, {args.device}, mode {args.mode}, {sweeps[5].shape[0]} points a sweep"
              + (f", {args.drives} drives)" if args.drives else ")"))
    print("host reads by call site, frames 5 on:")
    for site, n in counts.sites.most_common(12):
        print(f"  {n / len(steady):6.1f} a {unit}  {site}")


if __name__ == "__main__":
    main()
