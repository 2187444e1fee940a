"""Plant each bug of the table below in the working tree, run the tests meant to catch it, restore the file.

A planted bug is a one-place text substitution (``old`` must occur exactly once in ``path``); the check passes when
the named tests fail with the bug in and pass without it. Run from the repository root on an idle tree (it edits
files in place and restores them, also on Ctrl-C)::

    python bench/mutation_check.py            # every mutant
    python bench/mutation_check.py -k kabsch  # those whose name contains "kabsch"
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutant:
    name: str
    path: str
    old: str
    new: str
    tests: tuple[str, ...]


MUTANTS: tuple[Mutant, ...] = (
    Mutant("register() subsamples by first point, not barycentre", "kdd_warp/registration.py",
           'src_down = subsample(src, voxel, [src.shape[0]], "barycenter")',
           'src_down = subsample(src, voxel, [src.shape[0]], "first")',
           ("tests/test_register.py::test_descriptor_points_are_voxel_barycentres",)),
    Mutant("surfel spread threshold not scaled by n", "kernels/voxel_map.py",
           "if middle < min_spread2 * wp.float64(n):", "if middle < min_spread2:",
           ("tests/test_voxel_map.py::test_surfel_spread_is_a_variance",)),
    Mutant("icp() default kappa tau/3 instead of tau/9", "kdd_warp/ops/icp.py",
           "kernel = radius / 9.0 if kernel_scale", "kernel = radius / 3.0 if kernel_scale",
           ("tests/test_icp.py::test_icp_default_kernel_scale_is_distance_over_nine",)),
    Mutant("Gauss-Newton rank tolerance dropped", "kdd_warp/structures/gauss_newton.py",
           "RANK_TOL = 1e-10", "RANK_TOL = 0.0",
           ("tests/test_icp.py::test_noisy_near_degenerate_plane_is_flagged",)),
    Mutant("no map rebuild after the frame-1 re-deskew", "kdd_warp/odometry/pipeline.py",
           "self.bootstrap.restart_map(self.map, best.first_sweep, sweep.last)", "pass",
           ("tests/test_bootstrap.py::test_map_after_frame_1_holds_the_deskewed_sweep_0",)),
    Mutant("Kabsch without the reflection correction", "kernels/linalg.py",
           "return type(H)(V * wp.transpose(U))",
           "return type(H)(V * wp.diag(wp.vec3d(wp.float64(1.0), wp.float64(1.0), wp.sign(sigma[2])))"
           " * wp.transpose(U))",
           ("tests/test_ransac.py::test_kabsch_never_returns_a_reflection",)),
    Mutant("every nearest pair kept (no mutual check)", "kdd_warp/ops/matching.py",
           "return as_pairs(nearest, is_mutual(nearest))",
           "return as_pairs(nearest, torch.ones_like(is_mutual(nearest)))",
           ("tests/test_frontend.py::test_only_mutual_matches_reach_ransac",)),
    Mutant("scan-to-map correspondence distance 2 sigma", "kdd_warp/odometry/threshold.py",
           "return 3.0 * self.sigma", "return 2.0 * self.sigma",
           ("tests/test_scan_to_map.py::test_scan_to_map_icp_uses_three_sigma_and_kernel_sigma",)),
    Mutant("scan-to-map correspondence distance 4 sigma", "kdd_warp/odometry/threshold.py",
           "return 3.0 * self.sigma", "return 4.0 * self.sigma",
           ("tests/test_scan_to_map.py::test_scan_to_map_icp_uses_three_sigma_and_kernel_sigma",)),
    Mutant("scan-to-map kernel scale sigma/3", "kdd_warp/odometry/threshold.py",
           "        return self.sigma\n", "        return self.sigma / 3.0\n",
           ("tests/test_scan_to_map.py::test_scan_to_map_icp_uses_three_sigma_and_kernel_sigma",)),
    Mutant("RANSAC refit accepts a shrinking inlier set", "kdd_warp/ops/ransac.py",
           "if int(new_mask.sum()) < int(mask.sum()):", "if False:",
           ("tests/test_ransac.py::test_refinement_never_accepts_a_shrinking_inlier_set",)),
    Mutant("voxel map counts voxels as points", "kdd_warp/structures/voxel_map.py",
           'return int(self._t["counts"].sum())', 'return int((self._t["counts"] > 0).sum())',
           ("tests/test_voxel_map.py::test_memory_and_export",)),
    Mutant("hash lookups stop at tombstones", "kernels/voxel_hash.py",
           "        if k == EMPTY:\n", "        if k == EMPTY or k == TOMBSTONE:\n",
           ("tests/test_voxel_hash.py::test_probing_past_tombstones_matches_reference",)),
    Mutant("KPConv backward without once_differentiable", "kdd_warp/ops/kpconv.py",
           "    @once_differentiable", "    # @once_differentiable",
           ("tests/test_kpconv.py::test_double_backward_raises",)),
    Mutant("every front-end correction taken as a new speed", "kdd_warp/odometry/motion.py",
           "jump = corrected and not self._jumped", "jump = False",
           ("tests/test_motion.py",)),
    Mutant("front-end guess without the support margin", "kdd_warp/odometry/guess.py",
           "margin = 0.0 if first_motion else self.margin", "margin = 0.0",
           ("tests/test_guess.py",)),
    Mutant("no deskew", "kdd_warp/odometry/pipeline.py",
           "sweep.clouds = self.preprocess(sweep.points, sweep.stamps, self.motion.delta)",
           "sweep.clouds = self.preprocess(sweep.points, None, self.motion.delta)",
           ("tests/test_odometry.py::test_drift_at_10_m_s_from_standing_start",)),
)


def run_tests(tests: tuple[str, ...]) -> tuple[bool, str]:
    """``(passed, why)``: whether every test passes, and the first error line pytest printed otherwise (so that a
    mutant that merely fails to compile is told from one an assertion catches)."""
    command = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *tests]
    run = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
    errors = [line[1:].strip() for line in run.stdout.splitlines() if line.startswith("E ")]
    return run.returncode == 0, (errors[0] if errors else "")[:90]


def check(mutant: Mutant) -> tuple[bool, str, float]:
    """``(caught, why, seconds)``: the tests fail with the mutant planted, and pytest's first error line."""
    path = ROOT / mutant.path
    source = path.read_text()
    if source.count(mutant.old) != 1:
        raise SystemExit(f"{mutant.name}: the text to replace occurs {source.count(mutant.old)}× in {mutant.path}")
    t = time.perf_counter()
    try:
        path.write_text(source.replace(mutant.old, mutant.new))
        passed, why = run_tests(mutant.tests)
    finally:
        path.write_text(source)
    return not passed, why, time.perf_counter() - t


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-k", default="", help="only mutants whose name contains this")
    args = parser.parse_args()
    chosen = [m for m in MUTANTS if args.k in m.name]
    tests = sorted({t for m in chosen for t in m.tests})
    if not run_tests(tuple(tests))[0]:
        raise SystemExit("the tests fail on the unmodified tree: fix that first")
    missed = 0
    print("| planted bug | file | tests | caught | pytest's first error line | s |\n|---|---|---|---|---|---|")
    for mutant in chosen:
        caught, why, seconds = check(mutant)
        missed += not caught
        why = why.replace("|", "\\|")
        print(f"| {mutant.name} | `{mutant.path}` | {', '.join(f'`{t}`' for t in mutant.tests)} | "
              f"{'yes' if caught else '**no**'} | `{why}` | {seconds:.0f} |", flush=True)
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
