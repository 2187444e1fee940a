"""TCKDD vs FPFH: feature-match recall, inlier ratio and registration recall at 5000 / 2500 / 1000
keypoints on held-out synthetic pairs and the real LiDAR pairs of ../shared/data, the full ``register``
pipeline with each descriptor, and odometry drift with each ``KDDOdometry`` front-end on eight held-out sequences,
with every sweep and through two sensor dropouts (``dropout_frames``).

Every source scan is turned by a random z-rotation (the ground truth follows), so each pair is a global
registration problem; each real pair is evaluated under ``--real-rotations`` such rotations (TCKDD is not
rotation invariant, so one angle is a noisy sample) and its rows are means over them.
Both descriptors are computed densely on the same 0.3 m grid (TCKDD's level 0;
FPFH on the barycentre subsample with ``register``'s radii at that voxel), then K keypoints are kept:
TCKDD's K most salient (``select_keypoints``), FPFH's a seeded uniform random subset. Mutual nearest
matches; inlier = closer than 0.6 m under the ground truth; feature-match recall = share of pairs with
inlier ratio > 5 %; registration = RANSAC (50k hypotheses, 0.6 m) with RTE < 2 m and RRE < 5°.

    python bench/eval_descriptors.py --weights kdd_warp/models/weights/tckdd_kitti.pt --json out.json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from kdd_warp import registration
from kdd_warp.datasets.synthetic import simulate_scan
from kdd_warp.evaluation.metrics import absolute_trajectory_error, kitti_errors, relative_pose_error
from kdd_warp.models.keypoints import select_keypoints
from kdd_warp.models.recipe import EVAL_SEEDS, scene_poses, scene_spec, simulate_sequence
from kdd_warp.models.tckdd import TCKDD
from kdd_warp.models.train import SequencePairs
from kdd_warp.odometry.config import OdometryConfig
from kdd_warp.odometry.pipeline import KDDOdometry
from kdd_warp.ops.matching import match_descriptors
from kdd_warp.ops.ransac import ransac_register
from kdd_warp.ops.subsample import subsample
from kdd_warp.se3 import rotation_angle

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from fast_turns import run_kiss  # noqa: E402  (KISS-ICP at its defaults, one definition)

KEYPOINTS = (5000, 2500, 1000)
VOXEL = 0.3  # TCKDD "kitti" level-0 grid; FPFH is computed on the same grid
INLIER_DISTANCE, FMR_RATIO = 0.6, 0.05
MAX_RTE, MAX_RRE = 2.0, 5.0
HYPOTHESES = 50_000
# odometry variants: name -> OdometryConfig settings ("tckdd" is the default KDDOdometry() with the shipped weights;
# "kiss_icp": KISS-ICP 1.x at its defaults, deskewing exactly where kdd_warp gets timestamps)
VARIANTS = {"icp": {"mode": "icp"}, "fpfh": {"mode": "fpfh"}, "tckdd": {"mode": "tckdd"},
            "tckdd_always": {"mode": "tckdd", "front_end_schedule": "always"}, "kiss_icp": None}
MODES = ("icp", "fpfh", "tckdd")  # the variants run by default
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def errors(T: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(RTE m, RRE °) of an estimate against the ground truth."""
    d = np.linalg.inv(T_gt) @ T
    return float(np.linalg.norm(d[:3, 3])), float(np.degrees(rotation_angle(d[:3, :3])))


def real_pairs(root: Path) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """``(name, source, target, T_target_source)`` of the three outdoor LiDAR pairs."""
    from kdd_warp.datasets.io import read_open3d

    kitti = root / "kitti00_pair"
    car = root / "libpointmatcher_car_pair"
    row = next(line for line in (car / "carCloudList.csv").read_text().splitlines() if line.startswith("car_cloud401"))
    sg = root / "small_gicp_pair"
    return [
        ("kitti00_pair", np.fromfile(kitti / "000001_xyz.bin", dtype=np.float32).reshape(-1, 3),
         np.fromfile(kitti / "000000_xyzi.bin", dtype=np.float32).reshape(-1, 4)[:, :3],
         np.loadtxt(kitti / "T_0_1_velodyne_gicp_reference.txt")),
        ("small_gicp_pair", read_open3d(sg / "source.ply"), read_open3d(sg / "target.ply"),
         np.loadtxt(sg / "T_target_source.txt")),
        ("libpointmatcher_car_pair", np.loadtxt(car / "car_cloud401.csv")[:, :3].astype(np.float32),
         np.loadtxt(car / "car_cloud400.csv", delimiter=",", skiprows=1)[:, :3].astype(np.float32),
         np.array([float(v) for v in row.split(",")[1:]]).reshape(4, 4)),
    ]


def synthetic_pairs(per_scene: int) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """Pairs >= 10 m apart from the held-out scenes, ``per_scene`` evenly spaced ones per scene."""
    out = []
    for seed in EVAL_SEEDS:
        pairs = SequencePairs(simulate_sequence(scene_spec(seed)), 10.0)
        for k in np.linspace(0, len(pairs) - 1, per_scene).round().astype(int):
            p = pairs[int(k)]
            out.append((f"synthetic_{seed}_{pairs.indices[k][0]}", p.src, p.tgt, p.T_tgt_src))
    return out


def rotated(pairs, seed: int = 0, copies: int = 1):
    """Each pair ``copies`` times, its source turned about z by a random angle each time (the ground truth
    follows); with several copies, names get ``#j``."""
    rng = np.random.default_rng(seed)
    out = []
    for name, src, tgt, T in pairs:
        for j in range(copies):
            R = rot_z(rng.uniform(0, 2 * np.pi))
            out.append((name if copies == 1 else f"{name}#{j}", (src @ R[:3, :3].T).astype(np.float32),
                        tgt.astype(np.float32), T @ np.linalg.inv(R)))
    return out


def group_of(name: str) -> str:
    """The summary row a pair belongs to: the held-out synthetic set, or the real pair (all its rotations)."""
    return "synthetic (held out)" if name.startswith("synthetic") else name.split("#")[0]


def dense_tckdd(model: TCKDD, points: torch.Tensor):
    with torch.no_grad():
        return model(points)


def dense_fpfh(points: torch.Tensor):
    down = subsample(points, VOXEL, [points.shape[0]], "barycenter")[0]
    return registration._describe_fpfh(down, VOXEL)


def match_metrics(src, tgt, d_src, d_tgt, T_gt: np.ndarray) -> dict:
    """Inlier ratio of mutual matches and the RANSAC registration of the keypoints."""
    pairs = match_descriptors(d_src.float(), d_tgt.float(), mutual=True)
    T = torch.from_numpy(T_gt).float()
    moved = src[pairs[:, 0]] @ T[:3, :3].T + T[:3, 3]
    ratio = float(((moved - tgt[pairs[:, 1]]).norm(dim=1) < INLIER_DISTANCE).float().mean()) if len(pairs) else 0.0
    res = ransac_register(src, tgt, pairs, n_hypotheses=HYPOTHESES, inlier_threshold=INLIER_DISTANCE, seed=0)
    rte, rre = errors(res.transformation, T_gt)
    return {"matches": len(pairs), "inlier_ratio": ratio, "fmr": ratio > FMR_RATIO, "rte": rte, "rre": rre,
            "registered": bool(res.converged and rte < MAX_RTE and rre < MAX_RRE)}


def evaluate_pair(model: TCKDD, src: np.ndarray, tgt: np.ndarray, T_gt: np.ndarray, selection: str) -> dict:
    s, t = torch.from_numpy(src), torch.from_numpy(tgt)
    out = {}
    (ps, ds, ss), (pt, dt, st) = dense_tckdd(model, s), dense_tckdd(model, t)
    (fs, fds), (ft, fdt) = dense_fpfh(s), dense_fpfh(t)
    gen = torch.Generator().manual_seed(0)
    for k in KEYPOINTS:
        rs, rt = (select_keypoints(p, sal, k, method=selection, nms_radius=VOXEL * 1.5 if "nms" in selection else None)
                  for p, sal in ((ps, ss), (pt, st)))
        out[("tckdd", k)] = match_metrics(ps[rs], pt[rt], ds[rs], dt[rt], T_gt)
        rs, rt = (torch.randperm(p.shape[0], generator=gen)[:k] for p in (fs, ft))
        out[("fpfh", k)] = match_metrics(fs[rs], ft[rt], fds[rs], fdt[rt], T_gt)
    return out


def evaluate_register(weights: Path, src: np.ndarray, tgt: np.ndarray, T_gt: np.ndarray) -> dict:
    """The full ``register`` pipeline (auto voxel, RANSAC, ICP) with each descriptor."""
    out = {}
    for descriptor in ("fpfh", "tckdd"):
        t = time.perf_counter()
        res = registration.register(src, tgt, descriptor=descriptor, weights=weights if descriptor == "tckdd" else None)
        rte, rre = errors(res.transformation, T_gt)
        out[descriptor] = {"rte": rte, "rre": rre, "registered": bool(rte < MAX_RTE and rre < MAX_RRE),
                           "seconds": time.perf_counter() - t}
    return out


def dropout_frames(n_frames: int, seed: int) -> list[int]:
    """Frames a sequence keeps through two sensor dropouts of 4-8 sweeps each, one starting in frames 8-27 and
    one in 32-51, drawn from the seed (the odometry is not told: its constant-velocity prediction is then short
    by the whole dropout, several metres)."""
    rng = np.random.default_rng([seed, 13])
    keep = set(range(n_frames))
    for first, last in ((8, 28), (32, 52)):
        start = int(rng.integers(first, last))
        keep -= set(range(start, start + int(rng.integers(4, 9))))
    return sorted(keep)


def gap_frames(poses: np.ndarray, min_gap: float = 10.0) -> list[int]:
    """Frames of a drive kept so that consecutive sweeps are at least ``min_gap`` metres apart (a keyframe stream:
    the first step is as long as every other, with no motion prior)."""
    keep = [0]
    for i in range(1, len(poses)):
        if np.linalg.norm(poses[i][:3, 3] - poses[keep[-1]][:3, 3]) >= min_gap:
            keep.append(i)
    return keep


def simulate_frames(spec, indices: list[int]) -> list:
    """Only the frames ``indices`` of ``simulate_sequence(spec)`` (the same scans, seeds and sensor)."""
    scene, poses = scene_poses(spec)
    return [simulate_scan(scene, poses[i], scene.sweep_poses(i, spec.n_azimuth) if spec.motion_distortion else None,
                          spec.n_azimuth, spec.range_noise, spec.seed * 100003 + i, sensor=spec.sensor)
            for i in indices]


REGIMES = ("smooth", "dropout", "gaps")  # every sweep; two sensor dropouts (dropout_frames); >= 10 m apart
GAP_SWEEPS = 250  # the gaps regime draws its sweeps >= 10 m apart from this many frames of the drive
ODOMETRY_SEEDS = tuple(range(1000, 1008))  # held-out sequences (EVAL_SEEDS and four more; training: seeds 0-23)


def odometry_drift(weights: Path, n_frames: int, seeds=ODOMETRY_SEEDS, modes=MODES, regimes=REGIMES[:2]) -> dict:
    """Drift of each odometry variant (:data:`VARIANTS`) on every synthetic sequence of ``seeds``, in each of
    ``regimes`` (:data:`REGIMES`), and each variant's mean over the sequences of a regime: final position error
    (% of path), KITTI-style segment drift (translation % and °/100 m over segments of 10-80 % of the path, every
    start frame), ATE, the frame-to-frame RPE, frames/s, front-end runs, doubts, unexplained and lost frames, and the
    poses (for :func:`plot_dropout`). Per-point timestamps (deskewing) only for sequences with motion distortion."""
    out: dict = {regime: {} for regime in regimes}
    for seed in seeds:
        spec = scene_spec(seed, n_frames)
        frames = simulate_sequence(spec) if set(regimes) - {"gaps"} else []
        for regime in regimes:
            if regime == "gaps":
                long_spec = scene_spec(seed, GAP_SWEEPS)
                indices = gap_frames(scene_poses(long_spec)[1])
                kept, run_spec = simulate_frames(long_spec, indices), long_spec
            else:
                kept = [frames[i] for i in (range(n_frames) if regime == "smooth" else dropout_frames(n_frames, seed))]
                run_spec = spec
            gt = np.stack([np.linalg.inv(kept[0].pose) @ f.pose for f in kept])
            length = float(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())
            scene = out[regime][str(seed)] = {"spec": run_spec.__dict__, "path_m": length, "frames": len(kept),
                                              "gt": gt[:, :3, 3].round(3).tolist()}
            for mode in modes:
                t = time.perf_counter()
                if mode == "kiss_icp":
                    est, records = run_kiss(kept, run_spec.motion_distortion), []
                else:
                    settings = VARIANTS[mode]
                    odo = KDDOdometry(OdometryConfig(**settings, model_path=str(weights)
                                                     if settings["mode"] == "tckdd" else None))
                    for f in kept:
                        odo.register_frame(f.points, f.timestamps if run_spec.motion_distortion else None)
                    est, records = np.stack(odo.poses), odo.frames
                seconds = time.perf_counter() - t
                drift = float(np.linalg.norm(est[-1, :3, 3] - gt[-1, :3, 3]))
                segments = kitti_errors(gt, est, step=1)
                scene[mode] = {"final_error_m": drift, "drift_pct": 100 * drift / length,
                               "segment_drift_pct": segments.translation_pct,
                               "segment_rot_deg_per_100m": segments.rotation_deg_per_100m,
                               "ate_rmse_m": absolute_trajectory_error(gt, est)["rmse"],
                               "rpe_mm": 1000 * relative_pose_error(gt, est)["translation_rmse"],
                               "lost": sum(r.lost for r in records),
                               "unexplained": sum(r.unexplained for r in records),
                               "doubts": sum(r.doubt for r in records),
                               "front_end_runs": sum(bool(r.front_end) for r in records),
                               "ransac_guesses": sum(r.guess == "ransac" for r in records),
                               "seconds_per_frame": seconds / len(kept), "fps": len(kept) / seconds,
                               "positions": est[:, :3, 3].round(3).tolist()}
                print(f"{regime} {seed} {mode}: ATE {scene[mode]['ate_rmse_m']:.3f} m, final "
                      f"{scene[mode]['drift_pct']:.2f} %, {scene[mode]['fps']:.1f} frames/s, front-end on "
                      f"{scene[mode]['front_end_runs']} of {len(kept)}, unexplained {scene[mode]['unexplained']}, "
                      f"lost {scene[mode]['lost']}", flush=True)
    for regime in regimes:
        scenes = list(out[regime].values())
        keys = [k for k in scenes[0][modes[0]] if k != "positions"]
        out[regime]["mean"] = {mode: {k: float(np.mean([sc[mode][k] for sc in scenes])) for k in keys}
                               for mode in modes}
    return out


def plot_dropout(odometry: dict, path: Path) -> None:
    """Top view of every held-out sequence with dropouts: ground truth and each front-end's positions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if "dropout" not in odometry:
        return
    scenes = {k: v for k, v in odometry["dropout"].items() if k != "mean"}
    modes = list(next(iter(scenes.values())).keys() - {"spec", "path_m", "frames", "gt"}) if scenes else []
    modes = [m for m in VARIANTS if m in modes]
    columns = min(4, len(scenes))
    rows = -(-len(scenes) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(3.6 * columns, 3.2 * rows), squeeze=False)
    for ax in axes.flat[len(scenes):]:
        ax.axis("off")
    for ax, (seed, sc) in zip(axes.flat, scenes.items(), strict=False):
        gt = np.asarray(sc["gt"])
        ax.plot(gt[:, 0], gt[:, 1], "k-", lw=3, alpha=0.3, label="ground truth")
        for mode, style in zip(modes, ("C0.--", "C1s-", "C2o-", "C3^-"), strict=False):
            p = np.asarray(sc[mode]["positions"])
            ax.plot(p[:, 0], p[:, 1], style, ms=2.5, lw=1, label=f"{mode} ({sc[mode]['drift_pct']:.1f} %)")
        ax.set_title(f"scene {seed} ({sc['frames']} of {sc['spec']['n_frames']} sweeps)", fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _mean(records: list[dict], key: str) -> float:
    return float(np.mean([x[key] for x in records])) if records else float("nan")


def summarise(results: dict[str, dict]) -> list[dict]:
    """One row per (group, method, K): FMR, mean inlier ratio, registration recall, mean RTE/RRE of successes."""
    groups: dict[str, list[str]] = {}
    for n in results:
        groups.setdefault(group_of(n), []).append(n)
    rows = []
    for group, names in groups.items():
        for k in KEYPOINTS:
            for method in ("tckdd", "fpfh"):
                r = [results[n][(method, k)] for n in names]
                ok = [x for x in r if x["registered"]]
                rows.append({"group": group, "pairs": len(r), "K": k, "method": method, "fmr": _mean(r, "fmr"),
                             "inlier_ratio": _mean(r, "inlier_ratio"), "matches": _mean(r, "matches"),
                             "rr": _mean(r, "registered"), "rte": _mean(ok, "rte"), "rre": _mean(ok, "rre")})
    return rows


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = list(dict.fromkeys(r["group"] for r in rows))
    fig, axes = plt.subplots(1, len(groups), figsize=(3.2 * len(groups), 3.2), sharey=True)
    for ax, group in zip(np.atleast_1d(axes), groups, strict=True):
        for method, style in (("tckdd", "o-"), ("fpfh", "s--")):
            r = [x for x in rows if x["group"] == group and x["method"] == method]
            ax.plot([x["K"] for x in r], [100 * x["inlier_ratio"] for x in r], style, label=method.upper())
        ax.set_title(group, fontsize=9)
        ax.set_xlabel("keypoints")
        ax.set_xscale("log")
        ax.set_xticks(KEYPOINTS, [str(k) for k in KEYPOINTS])
        ax.minorticks_off()
    np.atleast_1d(axes)[0].set_ylabel("inlier ratio (%)")
    np.atleast_1d(axes)[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def markdown(rows: list[dict], pipeline: dict, odometry: dict | None) -> str:
    lines = ["| data | pairs | K | method | FMR | inlier ratio | mutual matches | RR | RTE (m) | RRE (°) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['group']} | {r['pairs']} | {r['K']} | {r['method'].upper()} | {r['fmr']:.2f} | "
              f"{100 * r['inlier_ratio']:.1f} % | {r['matches']:.0f} | {r['rr']:.2f} | {r['rte']:.2f} | "
              f"{r['rre']:.2f} |"
              for r in rows]
    lines += ["", "`register()` pipeline (auto voxel, RANSAC 100k, ICP), per pair:", "",
              "| pair | FPFH RTE / RRE | FPFH ok | TCKDD RTE / RRE | TCKDD ok | s (FPFH / TCKDD) |",
              "|---|---|---|---|---|---|"]
    for name, p in pipeline.items():
        f, t = p["fpfh"], p["tckdd"]
        lines.append(f"| {name} | {f['rte']:.3f} m / {f['rre']:.2f}° | {f['registered']} | {t['rte']:.3f} m / "
                     f"{t['rre']:.2f}° | {t['registered']} | {f['seconds']:.1f} / {t['seconds']:.1f} |")
    for label in ("fpfh", "tckdd"):
        lines.append(f"\nregister() recall {label.upper()}: "
                     f"{np.mean([p[label]['registered'] for p in pipeline.values()]):.2f}")
    if odometry:
        regimes = list(odometry)
        modes = list(next(iter(odometry.values()))["mean"])
        lines += ["", "Odometry on the held-out scenes (final error and segment drift, % of path; ATE RMSE, m; "
                  "frame-to-frame RPE, mm):", "",
                  "| regime | scene | sensor | sweeps | path (m) | "
                  + " | ".join(f"{m} final / segment / ATE / RPE" for m in modes) + " |",
                  "|---|---|---|---|---|" + "---|" * len(modes)]

        def cells(row):
            return " | ".join(f"{row[m]['drift_pct']:.2f} / {row[m]['segment_drift_pct']:.2f} / "
                              f"{row[m]['ate_rmse_m']:.3f} / {row[m]['rpe_mm']:.1f}" for m in modes)

        for regime in regimes:
            for seed, sc in odometry[regime].items():
                if seed != "mean":
                    lines.append(f"| {regime} | {seed} | {sc['spec']['sensor']} | {sc['frames']} | "
                                 f"{sc['path_m']:.1f} | {cells(sc)} |")
            mean = odometry[regime]["mean"]
            lines.append(f"| {regime} | **mean** | | | | {cells(mean)} |")
        for regime in regimes:
            mean = odometry[regime]["mean"]
            lines.append(f"\n{regime}: s/frame " + ", ".join(f"{m} {mean[m]['seconds_per_frame']:.2f}" for m in modes)
                         + "; lost frames " + ", ".join(f"{m} {mean[m]['lost']:.1f}" for m in modes)
                         + "; unexplained " + ", ".join(f"{m} {mean[m]['unexplained']:.1f}" for m in modes)
                         + "; front-end runs " + ", ".join(f"{m} {mean[m]['front_end_runs']:.1f}" for m in modes)
                         + "; front-end guesses taken " + ", ".join(f"{m} {mean[m]['ransac_guesses']:.1f}"
                                                                    for m in modes))
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", type=Path, required=True, help="a TCKDD.save file")
    parser.add_argument("--data", type=Path, default=DATA)
    parser.add_argument("--synthetic-per-scene", type=int, default=3)
    parser.add_argument("--real-rotations", type=int, default=4, help="random z-rotations per real pair")
    parser.add_argument("--rotations", type=int, default=None, help="override the weights' rotation averaging")
    parser.add_argument("--selection", default="sort", help="select_keypoints method for TCKDD")
    parser.add_argument("--odometry-frames", type=int, default=60,
                        help="frames per held-out sequence; 0 skips the odometry comparison")
    parser.add_argument("--odometry-seeds", default=",".join(map(str, ODOMETRY_SEEDS)),
                        help="comma-separated scene seeds (held out: 1000-1007; training: 0-23)")
    parser.add_argument("--modes", default=",".join(MODES), help=f"odometry variants of {sorted(VARIANTS)}")
    parser.add_argument("--regimes", default="smooth,dropout", help=f"of {REGIMES}")
    parser.add_argument("--plot", type=Path, default=Path(__file__).parent / "tckdd_inlier_ratio.png")
    parser.add_argument("--dropout-plot", type=Path, default=Path(__file__).parent / "odometry_dropout.png")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model = TCKDD.load(args.weights).eval()
    if args.rotations is not None:  # every TCKDD use below loads the weights from a file: write one with R set
        model.rotations = args.rotations
        args.weights = Path(tempfile.mkdtemp()) / f"rotations{args.rotations}_{args.weights.name}"
        model.save(args.weights, half=True)
    pairs = rotated(synthetic_pairs(args.synthetic_per_scene), seed=0)
    if args.data.is_dir():
        pairs += rotated(real_pairs(args.data), seed=1, copies=args.real_rotations)
    results, pipeline = {}, {}
    for name, src, tgt, T in pairs:
        t = time.perf_counter()
        results[name] = evaluate_pair(model, src, tgt, T, args.selection)
        pipeline[name] = evaluate_register(args.weights, src, tgt, T)
        print(f"{name}: {time.perf_counter() - t:.0f} s", {f"{m}@{k}": f"{v['inlier_ratio']:.3f}/{v['registered']}"
                                                          for (m, k), v in results[name].items()}, flush=True)
    rows = summarise(results)
    odometry = odometry_drift(args.weights, args.odometry_frames, [int(x) for x in args.odometry_seeds.split(",")],
                              args.modes.split(","), args.regimes.split(",")) if args.odometry_frames else None
    if rows:  # no pairs (an odometry-only run): no plot
        plot(rows, args.plot)
    if odometry:
        plot_dropout(odometry, args.dropout_plot)
    text = markdown(rows, pipeline, odometry)
    print(text)
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "pipeline": pipeline, "odometry": odometry,
                                         "pairs": {n: {f"{m}@{k}": v for (m, k), v in r.items()}
                                                   for n, r in results.items()}}, indent=1, default=float))


if __name__ == "__main__":
    main()
