"""The GPU time of the scan-to-map ICP on CUDA, timed with CUDA events: the captured Gauss-Newton run per sweep, and
its launches one at a time on a steady sweep's buffers.

    python bench/gpu/profile_icp.py [--frames 30] [--azimuth 2000] [--reps 50]

``torch.profiler`` lists a kernel of a conditional graph body once per graph launch, however many times the loop
runs it, so its GPU busy time leaves out most of the loop; events around the launches do not. Runs ``KDDOdometry``
(mode icp) over a generated 64-beam sequence, timing every graph launch (``wp.capture_launch``) of the steady sweeps
(frame 10 on), then replays on the last sweep's buffers, each in a graph of ``--reps`` of it: the system launch
with its search cache full (every search skipped) and the support launch (no cache: every search runs).
"""

from __future__ import annotations

import argparse
import statistics
from collections import defaultdict

import torch
import warp as wp
from profile_sweep import sequence


def event_ms(work, reps: int, before=None) -> float:
    """Median GPU milliseconds of ``work()`` over ``reps`` runs, ``before()`` (untimed) ahead of each."""
    times = []
    for _ in range(reps):
        if before is not None:
            before()
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        work()
        end.record()
        end.synchronize()
        times.append(start.elapsed_time(end))
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--azimuth", type=int, default=2000)
    parser.add_argument("--reps", type=int, default=50)
    args = parser.parse_args()
    from kdd_warp import KDDOdometry, OdometryConfig, _warp

    sweeps = sequence(args.frames, args.azimuth)
    odometry = KDDOdometry(OdometryConfig(mode="icp"), device="cuda")
    launch_graph, graph_ms, frame = wp.capture_launch, defaultdict(list), [0]

    def timed_launch(graph, *rest, **kw):  # every graph launch of a steady sweep, in stream order
        if frame[0] < 10:
            return launch_graph(graph, *rest, **kw)
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        launch_graph(graph, *rest, **kw)
        end.record()
        graph_ms[id(graph)].append((start, end))

    wp.capture_launch = timed_launch
    for frame[0], sweep in enumerate(sweeps):
        odometry.register_frame(sweep)
    torch.cuda.synchronize()
    wp.capture_launch = launch_graph
    gn_graph = id(odometry._gauss_newton._graph)
    for key, pairs in graph_ms.items():
        ms = [s.elapsed_time(e) for s, e in pairs]
        name = "Gauss-Newton run" if key == gn_graph else "other graph"
        print(f"{name}: {len(ms)} launches, median {statistics.median(ms):.3f} ms GPU, mean {statistics.mean(ms):.3f}")
    iterations = [f.iterations for f in odometry.frames[10:]]
    print(f"steady sweeps: {statistics.mean(iterations):.1f} Gauss-Newton iterations a sweep")

    gn, scan, vmap = odometry._gauss_newton, odometry._scan, odometry.map
    m = int(scan._count.item())
    system = vmap.icp_launcher(scan, gn)
    start = vmap.local_pose(odometry.poses[-1])

    def restart() -> None:  # RUNNING at the last pose, so the launches do their work
        gn._transform.write(start[None])
        gn._start.launch()

    def in_graph(launch) -> float:  # GPU ms of one launch, as a graph of args.reps of them replays it
        graph = _warp.capture("cuda:0", lambda: [launch() for _ in range(args.reps)])
        restart()
        return event_ms(lambda: wp.capture_launch(graph), 5) / args.reps

    with wp.ScopedStream(wp.stream_from_torch(torch.cuda.current_stream())):
        restart()
        system.launch()  # the cache full
        rows = {
            "system, cache full (searches skipped)": in_graph(system.launch),
            "support (no cache: every search)": in_graph(system.support),
        }
    split = getattr(scan, "split", False)  # an earlier tree profiled as the baseline has no split searches
    print(f"launches on the last sweep's buffers ({m} source points, {vmap.num_voxels} voxels, "
          f"{vmap.num_surfels} surfels, split searches: {split}), each in a graph of {args.reps}:")
    for name, ms in rows.items():
        print(f"  {1e3 * ms:8.1f} us  {name}")


if __name__ == "__main__":
    main()
