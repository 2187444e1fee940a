"""Training TCKDD on scan pairs with known relative pose.

Pairs come from any sequence reader with poses (frames at least ``min_distance`` apart, 10 m as in the
paper), from the synthetic generator, or from a folder of ``.npz`` pairs (``src``, ``tgt``,
``T_tgt_src``). Each step draws ``batch_pairs`` pairs, applies an independent random rotation to each scan
(any angle about z, and a tilt of up to ``max_tilt`` degrees about a random horizontal axis), runs each pair
(source and target stacked) through the model and averages the pair losses.
Under ``torch.distributed`` each rank takes every ``world``-th pair of the same global batch and
DistributedDataParallel averages the gradients, so N processes follow the trajectory of one process with
the combined batch. CLI hooks: :func:`add_arguments` and :func:`run` (``kdd-warp train``).
"""

from __future__ import annotations

import argparse
import os
import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import distributed as dist

from ..se3 import so3_exp
from .losses import LOSS_PRESETS, pair_loss
from .tckdd import TCKDD

CHECKPOINT = "checkpoint.pt"
FINAL_MODEL = "tckdd.pt"
LOSS_PLOT = "loss.png"


@dataclass
class ScanPair:
    """``src``/``tgt`` float32 ``[N, 3]`` scans and the 4x4 float64 pose mapping source into target."""

    src: np.ndarray
    tgt: np.ndarray
    T_tgt_src: np.ndarray


class SequencePairs:
    """Pairs ``(i, j)`` of a posed sequence, ``j`` the first frame after ``i`` at least ``min_distance``
    away; frames are read when a pair is accessed. ``T_tgt_src = inv(pose_i) @ pose_j``."""

    def __init__(self, sequence, min_distance: float = 10.0, stride: int = 1):
        poses = [sequence[i].pose for i in range(len(sequence))] if getattr(sequence, "poses", None) is None \
            else list(sequence.poses)
        if any(p is None for p in poses):
            raise ValueError("the sequence has no ground-truth poses: training needs them")
        positions = np.stack([p[:3, 3] for p in poses]) if poses else np.zeros((0, 3))
        self.sequence, self.poses, self.indices = sequence, poses, []
        for i in range(0, len(poses), stride):
            far = np.nonzero(np.linalg.norm(positions[i + 1:] - positions[i], axis=1) >= min_distance)[0]
            if far.size:
                self.indices.append((i, i + 1 + int(far[0])))

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, k: int) -> ScanPair:
        i, j = self.indices[k]
        T = np.linalg.inv(self.poses[i]) @ self.poses[j]
        return ScanPair(self.sequence[j].points, self.sequence[i].points, T)


def save_pair(path: str | Path, pair: ScanPair) -> None:
    np.savez(path, src=pair.src, tgt=pair.tgt, T_tgt_src=pair.T_tgt_src)


def load_pair_folder(root: str | Path) -> list[ScanPair]:
    """Every ``*.npz`` of ``root`` (sorted) with arrays ``src``, ``tgt``, ``T_tgt_src``."""
    files = sorted(Path(root).glob("*.npz"))
    if not files:
        raise FileNotFoundError(f"no .npz scan pairs in {root}")
    pairs = []
    for f in files:
        with np.load(f) as z:
            pairs.append(ScanPair(z["src"].astype(np.float32), z["tgt"].astype(np.float32),
                                  z["T_tgt_src"].astype(np.float64)))
    return pairs


def _tilt(rng: np.random.Generator, max_degrees: float) -> np.ndarray:
    """Rotation by a uniform angle in ``[0, max_degrees]`` about a uniformly drawn horizontal axis."""
    heading = rng.uniform(0, 2 * np.pi)
    return so3_exp(np.radians(rng.uniform(0.0, max_degrees)) * np.array([np.cos(heading), np.sin(heading), 0.0]))


def random_rotation(pair: ScanPair, rng: np.random.Generator, max_tilt: float = 0.0) -> ScanPair:
    """Independent random rotations of both scans, each any angle about z followed by a tilt of up to
    ``max_tilt`` degrees (a sensor mounted askew, a slope); the pose follows."""
    r_src, r_tgt = (_tilt(rng, max_tilt) @ so3_exp(np.array([0.0, 0.0, rng.uniform(0, 2 * np.pi)]))
                    for _ in range(2))
    T = pair.T_tgt_src.copy()
    T[:3, :3] = r_tgt @ T[:3, :3] @ r_src.T
    T[:3, 3] = r_tgt @ T[:3, 3]
    return ScanPair((pair.src @ r_src.T).astype(np.float32), (pair.tgt @ r_tgt.T).astype(np.float32), T)


def _pair_losses(model, pair: ScanPair, config, device, generator) -> dict[str, torch.Tensor]:
    src = torch.as_tensor(pair.src, dtype=torch.float32)
    tgt = torch.as_tensor(pair.tgt, dtype=torch.float32)
    points = torch.cat([src, tgt]).to(device)
    lengths = torch.tensor([src.shape[0], tgt.shape[0]], device=device)
    p0, desc, sal, len0 = model(points, lengths)
    n = int(len0[0])
    return pair_loss(p0[:n], p0[n:], torch.as_tensor(pair.T_tgt_src), desc[:n], desc[n:], sal[:n], sal[n:],
                     config, generator)


def _save_plot(history: list[float], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(np.arange(1, len(history) + 1), history)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title("TCKDD training loss")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _all_agree(flag: bool, device: str, world: int) -> bool:
    """``flag`` of rank 0 on every rank (ranks must stop at the same step)."""
    if world == 1:
        return flag
    value = torch.tensor([float(flag)], device=device)
    dist.broadcast(value, 0)
    return bool(value.item())


def train(
    pairs: Sequence[ScanPair],
    preset: str = "kitti",
    width: float = 1.0,
    steps: int = 1000,
    lr: float = 1e-3,
    batch_pairs: int = 1,
    device: str = "cpu",
    out_dir: str | Path | None = None,
    checkpoint_every: int = 100,
    resume: str | Path | None = None,
    seed: int = 0,
    augment: bool = True,
    max_tilt: float = 0.0,
    progress: bool = True,
    time_limit: float | None = None,
) -> tuple[TCKDD, list[float]]:
    """Train (or resume training) TCKDD; returns the model and the per-step mean loss history.

    ``out_dir`` receives ``checkpoint.pt`` (every ``checkpoint_every`` steps and at the end), the final
    ``tckdd.pt`` (:meth:`TCKDD.save`) and ``loss.png``. ``resume`` continues from a checkpoint up to
    ``steps`` at learning rate ``lr``. ``augment`` turns each scan by :func:`random_rotation` (tilts up to
    ``max_tilt`` degrees). ``time_limit`` (seconds) stops earlier, after the step that crosses it, and
    checkpoints there
    (a later run resumes). Inside an initialised ``torch.distributed`` group, each rank trains on its share of every
    batch (``batch_pairs`` must be a multiple of the world size) with DistributedDataParallel.
    """
    if len(pairs) == 0:
        raise ValueError("pairs is empty: nothing to train on")
    world = dist.get_world_size() if dist.is_initialized() else 1
    rank = dist.get_rank() if dist.is_initialized() else 0
    if batch_pairs % world:
        raise ValueError(f"batch_pairs ({batch_pairs}) must be a multiple of the world size ({world})")
    torch.manual_seed(seed)
    start, history, state = 0, [], None
    if resume is not None:
        state = torch.load(resume, map_location="cpu", weights_only=True)
        preset, width, seed = state["config"]["preset"], state["config"]["width"], state["config"]["seed"]
    model = TCKDD(preset, width, seed=seed, generate_kernel=state is None)
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    if state is not None:
        model.load_state_dict(state["model"])
        start, history = state["step"], list(state["history"])
    model.to(device)
    if state is not None:
        optimizer.load_state_dict(state["optimizer"])
        for group in optimizer.param_groups:  # the saved state carries the old rate
            group["lr"] = lr
    net = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model
    config = LOSS_PRESETS[preset]
    out = Path(out_dir) if out_dir is not None else None
    if out is not None and rank == 0:
        out.mkdir(parents=True, exist_ok=True)

    def checkpoint(step):
        if out is not None and rank == 0:
            torch.save({"config": model.config, "model": model.state_dict(), "optimizer": optimizer.state_dict(),
                        "step": step, "history": history}, out / CHECKPOINT)

    from tqdm import tqdm

    began = time.perf_counter()
    bar = tqdm(range(start, steps), disable=not progress or rank != 0, desc="train", initial=start, total=steps)
    for step in bar:
        batch = np.random.default_rng([seed, step]).integers(0, len(pairs), batch_pairs)
        optimizer.zero_grad()
        local = [(slot, int(batch[slot])) for slot in range(rank, batch_pairs, world)]
        total = torch.zeros((), device=device)
        for slot, index in local:
            pair = pairs[index]
            if augment:
                pair = random_rotation(pair, np.random.default_rng([seed, step, slot]), max_tilt)
            generator = torch.Generator().manual_seed(seed * 1_000_003 + step * 1009 + slot)
            loss = _pair_losses(net, pair, config, device, generator)["loss"] / len(local)
            loss.backward()
            total += loss.detach()
        optimizer.step()
        if world > 1:
            dist.all_reduce(total)
            total /= world
        history.append(float(total))
        bar.set_postfix(loss=f"{history[-1]:.4f}")
        if checkpoint_every and (step + 1) % checkpoint_every == 0:
            checkpoint(step + 1)
        if time_limit is not None and _all_agree(time.perf_counter() - began > time_limit, device, world):
            break
    checkpoint(len(history))  # one history entry per step, resumed ones included
    if out is not None and rank == 0:
        model.save(out / FINAL_MODEL)
        _save_plot(history, out / LOSS_PLOT)
    return model, history


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``kdd-warp train``. ``--source recipe``: the shipped weights' synthetic scenes
    (:mod:`~kdd_warp.models.recipe`); with ``--out`` holding a checkpoint it resumes from it."""
    parser.add_argument("data", nargs="?", help="KITTI root / sequence folder, or a folder of .npz pairs")
    parser.add_argument("--source", choices=("kitti", "synthetic", "pairs", "recipe"), default="kitti")
    parser.add_argument("--sequence", default=None, help="KITTI sequence (e.g. 00)")
    parser.add_argument("--min-distance", type=float, nargs="+", default=[10.0],
                        help="metres between the scans of a pair; several values pool the pairs of each")
    parser.add_argument("--synthetic-frames", type=int, default=60)
    parser.add_argument("--scenes", type=int, default=12, help="recipe: training scenes (seeds 0 .. scenes - 1)")
    parser.add_argument("--frames", type=int, default=30, help="recipe: frames per training scene")
    parser.add_argument("--azimuth", type=int, default=1000, help="recipe: azimuth steps per sweep")
    parser.add_argument("--preset", choices=sorted(LOSS_PRESETS), default="kitti")
    parser.add_argument("--width", type=float, default=1.0)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--batch-pairs", type=int, default=1)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--out", default="runs/tckdd", help="checkpoints, final model and loss plot")
    parser.add_argument("--checkpoint-every", type=int, default=100)
    parser.add_argument("--resume", default=None, help="checkpoint to continue from")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-augment", action="store_true")
    parser.add_argument("--max-tilt", type=float, default=0.0, help="augmentation tilt bound (degrees)")
    parser.add_argument("--nproc", type=int, default=1, help="processes (DistributedDataParallel)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--minutes", type=float, default=None, help="stop training after this wall time")
    parser.add_argument("--ship", default=None, help="recipe: after training, save fp16 weights under this name")
    parser.add_argument("--ship-only", action="store_true", help="recipe: only ship the run's latest checkpoint")
    parser.add_argument("--rotations", type=int, default=1, help="recipe: z-turns the shipped weights average over")
    parser.add_argument("--note", default="", help="recipe: free text stored in the weights' JSON")


def load_pairs(args: argparse.Namespace):
    """The training pairs an argument namespace asks for (several ``--min-distance`` values pool their pairs)."""
    if args.source == "pairs":
        return load_pair_folder(args.data)
    if args.source == "recipe":
        from .recipe import training_pairs, training_specs

        return training_pairs(training_specs(args.scenes, args.frames, args.azimuth), args.min_distance, args.device)
    from torch.utils.data import ConcatDataset

    from ..datasets import generate_sequence, open_sequence

    if args.source == "synthetic":
        sequence = open_sequence(generate_sequence(Path(args.out) / "synthetic", args.synthetic_frames, args.seed))
    elif args.data is None:
        raise ValueError("--source kitti needs the data path")
    else:
        sequence = open_sequence(args.data, args.sequence)
    pairs = [SequencePairs(sequence, d) for d in args.min_distance]
    return pairs[0] if len(pairs) == 1 else ConcatDataset(pairs)


def _train_kwargs(args: argparse.Namespace, time_limit: float | None) -> dict:
    resume = args.resume
    if resume is None and args.source == "recipe" and (Path(args.out) / CHECKPOINT).is_file():
        resume = Path(args.out) / CHECKPOINT  # the recipe resumes its run
    return dict(preset=args.preset, width=args.width, steps=args.steps, lr=args.lr, batch_pairs=args.batch_pairs,
                out_dir=args.out, checkpoint_every=args.checkpoint_every, resume=resume, seed=args.seed,
                augment=not args.no_augment, max_tilt=args.max_tilt, time_limit=time_limit)


def _worker(rank: int, world: int, port: int, device: str, pairs, kwargs: dict, queue) -> None:
    backend = "nccl" if device.startswith("cuda") else "gloo"
    dist.init_process_group(backend, init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    try:
        if device.startswith("cuda"):
            torch.cuda.set_device(rank)
            device = f"cuda:{rank}"
        else:
            torch.set_num_threads(max(1, (os.cpu_count() or 1) // world))
        _, history = train(pairs, device=device, progress=rank == 0, **kwargs)
        if rank == 0 and queue is not None:
            queue.put(history)
    finally:
        dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def train_distributed(pairs, nproc: int, device: str = "cpu", **kwargs) -> list[float]:
    """``train`` in ``nproc`` spawned processes (gloo on CPU, nccl with one GPU per rank on CUDA);
    returns rank 0's loss history."""
    import torch.multiprocessing as mp

    ctx = mp.get_context("spawn")
    queue = ctx.SimpleQueue()
    mp.spawn(_worker, args=(nproc, _free_port(), device, pairs, kwargs, queue), nprocs=nproc, join=True)
    return queue.get()


def run(args: argparse.Namespace) -> list[float]:
    """``kdd-warp train``: load pairs, train (spawning ``--nproc`` processes when > 1), return the losses; with the
    recipe's ``--ship NAME`` (or ``--ship-only``) write the run's latest checkpoint into the package."""
    began = time.perf_counter()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    history: list[float] = []
    if not args.ship_only:
        pairs = load_pairs(args)
        print(f"{len(pairs)} pairs in {time.perf_counter() - began:.0f} s", flush=True)
        limit = None if args.minutes is None else 60 * args.minutes - (time.perf_counter() - began)
        if args.nproc > 1:
            history = train_distributed(pairs, args.nproc, args.device, **_train_kwargs(args, limit))
        else:
            history = train(pairs, device=args.device, **_train_kwargs(args, limit))[1]
    if args.ship or args.ship_only:
        if args.source != "recipe" or not args.ship:
            raise ValueError("--ship NAME (and --ship-only) ship a --source recipe run")
        from .recipe import recipe_facts, ship, training_specs

        specs = training_specs(args.scenes, args.frames, args.azimuth)
        print("shipped", ship(Path(args.out), args.ship, recipe_facts(args, specs), args.rotations))
    return history
