"""Where the TCKDD front-end's time goes, piece by piece: the description (pyramid and network), keypoint
selection, matching, RANSAC and the map's saliency lookup, each synchronised, with its kernel launches and host
syncs on CUDA.

    python bench/gpu/profile_front_end.py [--device cuda] [--sweeps 12] [--azimuth 2000] [--rotations 1] [--floor]
                                          [--top N] [--eager]

Runs the odometry's front-end pieces (``TCKDDFrontEnd`` with the shipped weights, ``OdometryConfig()``'s settings)
on consecutive generated 64-beam sweeps (10 m/s, 10 Hz), the first two untimed; prints per piece the median
milliseconds and, on CUDA, the launches and synchronisations per sweep (``torch.profiler``; CUPTI sees Warp's
kernels too). ``--floor`` runs the same pieces on clouds of 320 points in eight clusters 100 m apart, whose kernels
cost next to nothing: what is left is the host's cost (Python, views, launches, syncs), the floor that a GPU run of
the real sweeps cannot go below while it is host-bound. On CUDA the network runs as ``describe`` runs it, a replayed
graph at padded level sizes with the pyramid inside it (``kdd_warp.models.graphed``: the piece ``describe``);
``--eager`` runs the pyramid and the network launch by launch instead.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections import Counter, defaultdict

import torch
from profile_sweep import sequence
from profiling import print_tables


def clusters(n: int, device: str) -> list[torch.Tensor]:
    """``n`` clouds of 8 clusters × 40 points (2 m boxes 100 m apart): every pyramid level small."""
    centres = torch.tensor([[100.0 * (k % 4), 100.0 * (k // 4), 0.0] for k in range(8)])
    clouds = []
    for i in range(n):
        g = torch.Generator().manual_seed(i)
        clouds.append((centres[:, None] + 2.0 * torch.rand(8, 40, 3, generator=g)).reshape(-1, 3).to(device))
    return clouds


def pieces(front_end, previous, points: torch.Tensor, rotations: int, graphed: bool) -> dict:
    """The front-end's work on one sweep against the ``previous`` features, as named closures run in order: with
    ``graphed``, ``describe`` (on CUDA the pyramid and the network in one replayed graph), else the pyramid and the
    network eagerly, apart."""
    from kdd_warp.ops.matching import mutual_pairs

    model, state = front_end.model, {}

    def describe():
        state["level0"], *state["out"] = model.describe(points, rotations)

    def pyramid():
        state["pyramid"] = model.pyramid(points)
        state["level0"] = state["pyramid"].points[0]

    def network():
        p = state["pyramid"]
        with torch.no_grad():
            state["out"] = model.forward_averaged(p, rotations) if rotations > 1 else model.forward_pyramid(p)

    def keypoints():
        state["features"] = front_end.select(state["level0"], *state["out"])

    def matching():
        state["matches"] = mutual_pairs(state["features"].descriptors, previous.descriptors)

    def ransac():
        front_end.ransac(state["features"], previous, state["matches"])

    described = {"describe": describe} if graphed else {"pyramid": pyramid, "network": network}
    return {**described, "keypoints": keypoints, "matching": matching, "ransac": ransac}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--sweeps", type=int, default=12)
    parser.add_argument("--azimuth", type=int, default=2000)
    parser.add_argument("--rotations", type=int, default=1)
    parser.add_argument("--floor", action="store_true", help="tiny clustered clouds: the host's cost alone")
    parser.add_argument("--top", type=int, default=0, help="CUDA: each piece's N costliest kernels and calls")
    parser.add_argument("--eager", action="store_true", help="CUDA: the network eagerly, not as a replayed graph")
    args = parser.parse_args()
    from kdd_warp import OdometryConfig
    from kdd_warp.odometry.frontend import TCKDDFrontEnd

    config = OdometryConfig().front_end
    cuda = args.device.startswith("cuda")
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    front_end = TCKDDFrontEnd(config, torch.device(args.device), saliency_radius=1.0)
    clouds = clusters(args.sweeps, args.device) if args.floor else sequence(args.sweeps, args.azimuth, args.device)
    previous = front_end.features(clouds[0])
    ms: dict[str, list[float]] = defaultdict(list)
    launches: dict[str, Counter] = defaultdict(Counter)
    for i, points in enumerate(clouds[1:], 1):
        steps = pieces(front_end, previous, points, args.rotations, cuda and not args.eager)
        for name, step in steps.items():
            sync()
            if cuda and i == len(clouds) - 1:  # the last sweep under the profiler, piece by piece
                activities = [torch.profiler.ProfilerActivity.CPU, torch.profiler.ProfilerActivity.CUDA]
                with torch.profiler.profile(activities=activities) as prof:
                    step()
                    sync()
                for event in prof.events():
                    if "CUDA" in str(getattr(event, "device_type", "")) and event.device_time_total > 0:
                        launches[name]["kernels"] += 1
                        launches[name]["gpu_us"] += event.device_time_total
                    elif "Synchronize" in event.name:
                        launches[name]["syncs"] += 1
                if args.top:
                    print(f"== {name}")
                    print_tables(prof, 1, name, kernels=args.top, calls=args.top // 2)
                continue
            start = time.perf_counter()
            step()
            sync()
            if i >= 2:
                ms[name].append(1e3 * (time.perf_counter() - start))
        previous = front_end.features(points)
    total = sum(statistics.median(v) for v in ms.values())
    print(f"{args.device}: TCKDD front-end{' host floor' if args.floor else ''}, {clouds[1].shape[0]} points a sweep, "
          f"rotations {args.rotations}{', eager network' if args.eager or not cuda else ''}, "
          f"median of {len(ms['keypoints'])} sweeps: {total:.2f} ms")
    for name, values in ms.items():
        extra = ""
        if cuda:
            c = launches[name]
            extra = f"  {c['kernels']:5d} kernels  {c['gpu_us'] / 1e3:7.3f} ms GPU  {c['syncs']:4d} syncs"
        print(f"  {name:10s} {statistics.median(values):8.2f} ms{extra}")


if __name__ == "__main__":
    main()
