"""The recipe of the shipped TCKDD weights: synthetic LiDAR training scenes, their pairs, and shipping a run.

Training scenes (seeds ``0 .. scenes - 1``) vary speed, range noise, motion distortion, the sensor's beam pattern
and height, and the street's width (:func:`scene_spec`); the evaluation scenes (:data:`EVAL_SEEDS`) are never
trained on. Pairs are frames at least ``min_distance`` metres apart (:class:`~.train.SequencePairs`; several
distances pool their pairs). ``kdd-warp train --source recipe`` trains on them (docs/training.md gives the shipped
runs' commands); :func:`ship` writes a run's latest checkpoint into the package as fp16 weights with its facts.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
from torch.utils.data import ConcatDataset

from ..datasets.synthetic import BUILDING_SETBACK, ROAD_HALF_WIDTH, SENSOR_HEIGHT, SyntheticScene, simulate_scan
from .tckdd import TCKDD, WEIGHTS
from .train import CHECKPOINT, SequencePairs

EVAL_SEEDS = (1000, 1001, 1002, 1003)  # held out; training scenes are seeds 0 .. scenes - 1


@dataclass
class SceneSpec:
    """One synthetic sequence: scene seed, street shape and sensor/motion settings."""

    seed: int
    speed: float
    range_noise: float
    motion_distortion: bool
    n_frames: int = 30
    n_azimuth: int = 1000
    sensor: str = "hdl64"
    sensor_height: float = SENSOR_HEIGHT
    road_half_width: float = ROAD_HALF_WIDTH
    building_setback: tuple[float, float] = BUILDING_SETBACK


def scene_spec(seed: int, n_frames: int = 30, n_azimuth: int = 1000) -> SceneSpec:
    """Settings drawn from the seed: speed 4-14 m/s, range noise 0-3 cm, motion distortion half the time, a
    sensor of :data:`~kdd_warp.datasets.synthetic.SENSORS` (HDL-64E 35 %, HDL-32E 30 %, OS1-64 20 %, VLP-16 15 %)
    mounted 1.6-2.0 m high, a narrow street (road half-width 3.5-5 m, buildings 0.5-3 m from the kerb) 40 % of the
    time, and of the rest, an alley (half-width 1.8-3.5 m, walls 0.3-1.5 m from its edge, no parked cars) a quarter
    of the time."""
    rng = np.random.default_rng([seed, 7])
    spec = SceneSpec(seed, float(rng.uniform(4.0, 14.0)), float(rng.choice([0.0, 0.01, 0.02, 0.03])),
                     bool(rng.random() < 0.5), n_frames, n_azimuth)
    spec.sensor = str(rng.choice(["hdl64", "hdl32", "os1-64", "vlp16"], p=[0.35, 0.3, 0.2, 0.15]))
    spec.sensor_height = float(rng.uniform(1.6, 2.0))
    if rng.random() < 0.4:
        spec.road_half_width, spec.building_setback = float(rng.uniform(3.5, 5.0)), (0.5, 3.0)
    elif rng.random() < 0.25:
        spec.road_half_width, spec.building_setback = float(rng.uniform(1.8, 3.5)), (0.3, 1.5)
    return spec


def scene_poses(spec: SceneSpec) -> tuple[SyntheticScene, np.ndarray]:
    """The spec's scene and its end-of-sweep world poses ``[n_frames, 4, 4]``."""
    scene = SyntheticScene(spec.seed, spec.n_frames, spec.speed, sensor_height=spec.sensor_height,
                           road_half_width=spec.road_half_width, building_setback=spec.building_setback)
    return scene, scene.trajectory.poses(scene.frame_time(np.arange(spec.n_frames)))


def simulate_sequence(spec: SceneSpec, device: str = "cpu") -> list:
    """The spec's frames (:class:`~kdd_warp.datasets.frame.Frame` with ground-truth ``pose``), ray-cast on the
    Warp ``device``."""
    scene, poses = scene_poses(spec)
    frames = []
    for i in range(spec.n_frames):
        columns = scene.sweep_poses(i, spec.n_azimuth) if spec.motion_distortion else None
        frames.append(simulate_scan(scene, poses[i], columns, spec.n_azimuth, spec.range_noise,
                                    spec.seed * 100003 + i, device=device, sensor=spec.sensor))
    return frames


def training_specs(scenes: int, n_frames: int, n_azimuth: int) -> list[SceneSpec]:
    """The training scenes, seeds ``0 .. scenes - 1`` (below the held-out :data:`EVAL_SEEDS`)."""
    if not 0 < scenes <= min(EVAL_SEEDS):
        raise ValueError(f"--scenes must be in [1, {min(EVAL_SEEDS)}] (evaluation scenes are held out)")
    return [scene_spec(s, n_frames, n_azimuth) for s in range(scenes)]


def training_pairs(specs: list[SceneSpec], min_distances: list[float], device: str = "cpu") -> ConcatDataset:
    """Every scene's pairs at each of ``min_distances`` (pooled in that order)."""
    sequences = [simulate_sequence(s, device) for s in specs]
    return ConcatDataset([SequencePairs(seq, d) for seq in sequences for d in min_distances])


def count_pairs(spec: SceneSpec, min_distance: float) -> int:
    """Training pairs of a scene, from its poses alone (no ray casting)."""
    return len(SequencePairs(SimpleNamespace(poses=list(scene_poses(spec)[1])), min_distance))


def ship(run_dir: Path, name: str, facts: dict, rotations: int = 1) -> Path:
    """Save the run's latest checkpoint as fp16 weights in the package folder, with a JSON of its facts;
    ``rotations``: the z-turns the shipped model averages over at inference."""
    state = torch.load(run_dir / CHECKPOINT, map_location="cpu", weights_only=True)
    model = TCKDD(**{**state["config"], "rotations": rotations}, generate_kernel=False)
    model.load_state_dict(state["model"])
    WEIGHTS.mkdir(parents=True, exist_ok=True)
    path = WEIGHTS / name
    model.save(path, half=True)
    history = state["history"]
    facts = {**facts, "file": name, "config": model.config, "steps": state["step"],
             "parameters": sum(p.numel() for p in model.parameters()), "bytes": path.stat().st_size,
             "loss_first_20": float(np.mean(history[:20])), "loss_last_20": float(np.mean(history[-20:]))}
    path.with_suffix(".json").write_text(json.dumps(facts, indent=2) + "\n")
    return path


def recipe_facts(args, specs: list[SceneSpec]) -> dict:
    """The facts a shipped file keeps of the recipe run that trained it (``kdd-warp train`` arguments)."""
    n_pairs = sum(count_pairs(s, d) for s in specs for d in args.min_distance)
    return {"note": args.note, "data": "synthetic (kdd_warp.datasets.synthetic)",
            "train_scenes": [asdict(s) for s in specs], "eval_scenes_held_out": list(EVAL_SEEDS), "pairs": n_pairs,
            "min_distance_m": args.min_distance,
            "augmentation": f"independent random z-rotation and a tilt of up to {args.max_tilt} deg of both scans",
            "lr": args.lr, "batch_pairs": args.batch_pairs, "device": args.device, "torch_threads": args.threads,
            "command": "kdd-warp train --source recipe "
            f"--out {args.out} --width {args.width} --steps {args.steps} --lr {args.lr} --scenes {args.scenes} "
            f"--min-distance {' '.join(map(str, args.min_distance))} --max-tilt {args.max_tilt} "
            f"--frames {args.frames} --azimuth {args.azimuth} --device {args.device} --ship {args.ship} "
            f"--rotations {args.rotations}"}
