"""The GPU time of the scan-to-map ICP on CUDA, timed with CUDA events: the captured Gauss-Newton run per sweep, and
its launches one at a time on a steady sweep's buffers.

    python bench/gpu/profile_icp.py [--frames 30] [--azimuth 2000] [--reps 50]

``torch.profiler`` lists a kernel of a conditional graph body once per graph launch, however many times the loop
runs it, so its GPU busy time leaves out most of the loop; events around the launches do not. Runs ``KDDOdometry``
(mode icp) over a generated 64-beam sequence, timing every graph launch (``wp.capture_launch``) of the steady sweeps
(frame 10 on), with loop bodies of one step and of ``STEPS_PER_TEST``, then replays on the last sweep's buffers,
each in a graph of ``--reps`` of them: the run's start, with the system launch (its search cache full: every search
skipped), with the step too, and the support launch (no cache: every search runs).
"""

from __future__ import annotations

import argparse
import statistics
import time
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


def graph_times(odometry, sweeps, steps_per_test):
    """Run ``odometry`` over ``sweeps``, timing every graph launch (``wp.capture_launch``) of the steady sweeps in
    stream order; print the medians and return the odometry."""
    launch_graph, graph_ms, host_us, frame = wp.capture_launch, defaultdict(list), defaultdict(list), [0]

    def timed_launch(graph, *rest, **kw):
        if frame[0] < 10:
            return launch_graph(graph, *rest, **kw)
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        begin = time.perf_counter()
        launch_graph(graph, *rest, **kw)
        host_us[id(graph)].append(1e6 * (time.perf_counter() - begin))
        end.record()
        graph_ms[id(graph)].append((start, end))

    wp.capture_launch = timed_launch
    try:
        for frame[0], sweep in enumerate(sweeps):
            odometry.register_frame(sweep)
        torch.cuda.synchronize()
    finally:
        wp.capture_launch = launch_graph
    gn_graph = id(odometry._gauss_newton._graph)
    iterations = statistics.mean(f.iterations for f in odometry.frames[10:])
    print(f"steps a loop test: {steps_per_test}; {iterations:.1f} Gauss-Newton iterations a steady sweep")
    for key, pairs in graph_ms.items():
        ms = [s.elapsed_time(e) for s, e in pairs]
        name = "Gauss-Newton run" if key == gn_graph else "other graph"
        print(f"  {name}: {len(ms)} launches, median {statistics.median(ms):.3f} ms GPU, "
              f"mean {statistics.mean(ms):.3f}; the host's launch call {statistics.median(host_us[key]):.1f} us")
    return odometry


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--azimuth", type=int, default=2000)
    parser.add_argument("--reps", type=int, default=50)
    args = parser.parse_args()
    from kdd_warp.kernels import gauss_newton as steps

    from kdd_warp import KDDOdometry, OdometryConfig, _warp
    from kdd_warp.structures import gauss_newton

    sweeps = sequence(args.frames, args.azimuth)
    per_test = getattr(gauss_newton, "STEPS_PER_TEST", None)  # an earlier tree (the baseline) may have none
    for steps_per_test in sorted({1, per_test} - {None}) or [None]:
        if steps_per_test is not None:
            gauss_newton.STEPS_PER_TEST = steps_per_test
        odometry = graph_times(KDDOdometry(OdometryConfig(mode="icp"), device="cuda"), sweeps, steps_per_test)

    gn, scan, vmap = odometry._gauss_newton, odometry._scan, odometry.map
    m = int(scan._count.item())
    system = vmap.icp_launcher(scan, gn)
    start = vmap.local_pose(odometry.poses[-1])

    def restart() -> None:  # RUNNING, sums zero (the transform as the steps leave it)
        gn._start.launch()

    rule = steps.StopRule()  # never converges: every step solves
    rule.min_pairs, rule.rank_tol, rule.tolerance, rule.max_iterations = 6, wp.float64(1e-10), wp.float64(0.0), 1 << 30
    step = wp.launch_tiled(steps.gauss_newton_step, dim=[1], device="cuda:0", record_cmd=True,
                           inputs=[gn.buffers, rule],
                           block_dim=getattr(steps, "BLOCK_DIM", getattr(gauss_newton, "STEP_BLOCK_DIM", 256)))

    def in_graph(*launches) -> float:  # GPU ms of the launches, as a graph of args.reps of them replays them
        graph = _warp.capture("cuda:0", lambda: [[f() for f in launches] for _ in range(args.reps)])
        return event_ms(lambda: wp.capture_launch(graph), 5) / args.reps

    with wp.ScopedStream(wp.stream_from_torch(torch.cuda.current_stream())):
        gn._transform.write(start[None])
        restart()
        system.launch()  # the cache full
        rows = {
            "start": in_graph(restart),
            "start, system (cache full: searches skipped)": in_graph(restart, system.launch),
            "start, system, step": in_graph(restart, system.launch, step.launch),
            "start, support (no cache: every search)": in_graph(restart, system.support),
        }
        if gn._sums._fold is not None and hasattr(steps, "step_run"):  # where the step's time goes (step_probe.py)
            import step_probe

            fold = gn._sums._fold.launch
            one = wp.launch(step_probe.step_one_thread, 1, device="cuda:0", record_cmd=True,
                            inputs=[gn.buffers, rule])
            empty = wp.launch(step_probe.nothing, 1, device="cuda:0", record_cmd=True, inputs=[gn.buffers])
            rows["start, system, an empty kernel"] = in_graph(restart, system.launch, empty.launch)
            rows["start, system, fold_partials"] = in_graph(restart, system.launch, fold)
            rows["start, system, fold_partials, step in one thread"] = in_graph(restart, system.launch, fold,
                                                                               one.launch)
            sums = gn._sums  # the same rows as flat float64 views, for the probe's column-wise kernels
            rows_n = sums._H.shape[0]
            flat = [_warp.to_warp(sums._H.view(rows_n, 36)), _warp.to_warp(sums._g),
                    _warp.to_warp(sums._chi2), _warp.to_warp(sums._pairs)]
            zero = wp.launch(step_probe.zero_rows, (rows_n, 36), device="cuda:0", record_cmd=True, inputs=flat)
            columns = wp.launch(step_probe.fold_columns, 44, device="cuda:0", record_cmd=True, inputs=flat)
            rows["the run's rows zeroed a thread an element (start: both runs' rows, a thread a row)"] = in_graph(
                zero.launch)
            rows["start, system, fold_columns"] = in_graph(restart, system.launch, columns.launch)
            rows["start, system, fold_columns, step in one thread"] = in_graph(restart, system.launch,
                                                                              columns.launch, one.launch)
            if hasattr(gn._support, "fold_pairs"):  # the support's fold: all sums (atomics) against the count alone
                rows["start, support, fold_partials"] = in_graph(restart, system.support, gn._support.fold)
                rows["start, support, fold_pairs"] = in_graph(restart, system.support, gn._support.fold_pairs)
            for block in (128, 256):
                tiled = wp.launch_tiled(steps.gauss_newton_step, dim=[1], device="cuda:0", record_cmd=True,
                                        inputs=[gn.buffers, rule], block_dim=block)
                rows[f"start, system, step (block of {block})"] = in_graph(restart, system.launch, tiled.launch)
            saved = gauss_newton.CUDA_PARTIAL_ROWS
            for partial_rows in (32, 64):  # fewer partial rows: fewer to fold, more atomics at each address
                gauss_newton.CUDA_PARTIAL_ROWS = partial_rows
                other = gauss_newton.DeviceGaussNewton("cuda:0")
                other_system = vmap.icp_launcher(scan, other)
                other._transform.write(start[None])
                other_step = wp.launch_tiled(steps.gauss_newton_step, dim=[1], device="cuda:0", record_cmd=True,
                                             inputs=[other.buffers, rule], block_dim=steps.BLOCK_DIM)
                rows[f"start, system, step ({partial_rows} partial rows)"] = in_graph(
                    other._start.launch, other_system.launch, other_step.launch)
            gauss_newton.CUDA_PARTIAL_ROWS = saved
    split = getattr(scan, "split", False)  # an earlier tree profiled as the baseline has no split searches
    print(f"launches on the last sweep's buffers ({m} source points, {vmap.num_voxels} voxels, "
          f"{vmap.num_surfels} surfels, split searches: {split}), each in a graph of {args.reps}:")
    for name, ms in rows.items():
        print(f"  {1e3 * ms:8.1f} us  {name}")


if __name__ == "__main__":
    main()
