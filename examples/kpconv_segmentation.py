"""Train a small KPConv segmenter (kdd_warp.nn) to tell the ground from the rest on generated LiDAR scans.

The synthetic LiDAR knows the surface each ray hit (``Frame.material``): road, sidewalk and terrain are the ground,
buildings, poles, cars, trees and bushes the rest. The network sees geometry only (every input feature is 1):
two levels of KPConv blocks (the coarse one on a grid subsample, reached by a strided residual block, brought
back by nearest upsampling) and a linear head, trained with cross-entropy on scans of some scenes and tested on
a scene it never saw, against the accuracy of always answering the majority class::

    python examples/kpconv_segmentation.py                 # about a minute on a CPU
    python examples/kpconv_segmentation.py --device cuda

The neighbour tables are searched once per scan (``layer.neighbors``) and reused every step: a random turn
about z, the augmentation, keeps every distance and so every neighbourhood.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

import kdd_warp
from kdd_warp import nn as knn
from kdd_warp.datasets.synthetic import GROUND, SyntheticScene, simulate_scan


@dataclass
class Scan:
    """A subsampled scan, its ground labels and the neighbour tables of the network's two levels."""

    points: torch.Tensor  # [N, 3] level 0
    labels: torch.Tensor  # [N] 1 = ground
    coarse: torch.Tensor  # [M, 3] level 1
    neighbors: torch.Tensor  # [N, H] level 0 into level 0
    pools: torch.Tensor  # [M, H] level 1 into level 0
    coarse_neighbors: torch.Tensor  # [M, H] level 1 into level 1
    upsample: torch.Tensor  # [N] nearest level-1 point of each level-0 point


class Segmenter(nn.Module):
    """KPConv block and residual block at ``radius``, a strided residual block onto the coarse level and one more
    there at ``2 * radius``, nearest upsampling, concatenation with the fine features, unary block, linear head."""

    def __init__(self, radius: float, width: int = 16, classes: int = 2):
        super().__init__()
        self.conv = knn.KPConvBlock(1, width, radius)
        self.fine = knn.ResidualBlock(width, 2 * width, radius)
        self.down = knn.ResidualBlock(2 * width, 2 * width, 2 * radius, strided=True)
        self.coarse = knn.ResidualBlock(2 * width, 4 * width, 2 * radius)
        self.up = knn.UnaryBlock(6 * width, 2 * width)
        self.head = nn.Linear(2 * width, classes)

    def forward(self, scan: Scan, points: torch.Tensor, coarse: torch.Tensor) -> torch.Tensor:
        x = torch.ones(points.shape[0], 1, device=points.device)
        x = self.conv(points, x, neighbors=scan.neighbors)
        fine = self.fine(points, x, neighbors=scan.neighbors)
        y = self.down(points, fine, neighbors=scan.pools, queries=coarse)
        y = self.coarse(coarse, y, neighbors=scan.coarse_neighbors)
        return self.head(self.up(torch.cat([y[scan.upsample], fine], dim=1)))

    def tables(self, points: torch.Tensor, coarse: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The neighbour tables of a scan: level 0, pooling into level 0, level 1."""
        return (self.conv.neighbors(points), self.down.neighbors(points, queries=coarse),
                self.coarse.neighbors(coarse))


def make_scans(model: Segmenter, seeds: list[int], frames: int, n_azimuth: int, voxel: float,
               device: str) -> list[Scan]:
    """``frames`` scans of each scene seed, subsampled at ``voxel`` (labels: the majority of each voxel's points)."""
    scans = []
    for seed in seeds:
        scene = SyntheticScene(seed=seed, n_frames=frames)
        for pose in scene.trajectory.poses(scene.frame_time(np.arange(frames))):
            frame = simulate_scan(scene, pose, n_azimuth=n_azimuth, seed=seed)
            raw = torch.from_numpy(frame.points).to(device)
            ground = torch.from_numpy(np.isin(frame.material, GROUND)).to(device)
            points, _, inverse = kdd_warp.grid_subsample(raw, voxel)
            votes = torch.zeros(points.shape[0], 2, device=device).index_add_(
                0, inverse, nn.functional.one_hot(ground.long(), 2).float())
            coarse = kdd_warp.grid_subsample(points, 2 * voxel).points
            upsample = kdd_warp.knn(points, coarse, 1).indices[:, 0]
            scans.append(Scan(points, votes.argmax(1), coarse, *model.tables(points, coarse), upsample))
    return scans


def turned(points: torch.Tensor, angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return points @ torch.tensor([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]], device=points.device)


@torch.no_grad()
def accuracy(model: Segmenter, scans: list[Scan]) -> float:
    model.eval()
    right = sum(int((model(s, s.points, s.coarse).argmax(1) == s.labels).sum()) for s in scans)
    model.train()
    return right / sum(s.labels.numel() for s in scans)


def train(args: argparse.Namespace) -> dict:
    """Train for ``args.seconds`` (or ``args.steps``) and return the figures the script prints."""
    torch.manual_seed(args.seed)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    model = Segmenter(args.radius_factor * args.voxel).to(args.device)
    t0 = time.perf_counter()
    train_scans = make_scans(model, list(range(args.train_scenes)), args.frames, args.azimuth, args.voxel, args.device)
    test_scans = make_scans(model, [100], 1, args.azimuth, args.voxel, args.device)
    labels = torch.cat([s.labels for s in test_scans])
    majority = max(float(labels.float().mean()), 1.0 - float(labels.float().mean()))
    print(f"{len(train_scans)} training scans, {len(test_scans)} test scan(s) of an unseen scene, "
          f"{sum(s.points.shape[0] for s in train_scans)} training points ({time.perf_counter() - t0:.1f} s)")
    optimizer = torch.optim.Adam(model.parameters(), lr=args.lr)
    t0, step, loss = time.perf_counter(), 0, math.nan
    while step < args.steps and time.perf_counter() - t0 < args.seconds:
        scan = train_scans[int(rng.integers(len(train_scans)))]
        angle = float(rng.uniform(0, 2 * math.pi))
        logits = model(scan, turned(scan.points, angle), turned(scan.coarse, angle))
        loss = nn.functional.cross_entropy(logits, scan.labels)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        step += 1
        if step % 20 == 0:
            print(f"step {step}: loss {loss.item():.3f} ({time.perf_counter() - t0:.0f} s)")
    seconds = time.perf_counter() - t0
    result = {"steps": step, "train_seconds": seconds, "loss": float(loss.detach()),
              "test_accuracy": accuracy(model, test_scans), "majority_accuracy": majority}
    print(f"{step} steps in {seconds:.1f} s: test accuracy {result['test_accuracy']:.3f} against "
          f"{majority:.3f} for always answering the majority class")
    return result


def positive(kind: type):
    def parse(text: str):
        value = kind(text)
        if not value > 0:
            raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
        return value

    return parse


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--seconds", type=positive(float), default=60.0, help="training time budget (s)")
    p.add_argument("--steps", type=positive(int), default=10**9, help="at most this many steps")
    p.add_argument("--train-scenes", type=positive(int), default=3, help="scene seeds 0..N-1 to train on")
    p.add_argument("--frames", type=positive(int), default=2, help="scans per training scene")
    p.add_argument("--azimuth", type=positive(int), default=1000, help="azimuth steps per scan (2000: an HDL-64E's)")
    p.add_argument("--voxel", type=positive(float), default=0.3, help="subsampling voxel (m)")
    p.add_argument("--radius-factor", type=positive(float), default=2.5, help="KPConv radius in voxels (level 0)")
    p.add_argument("--lr", type=positive(float), default=0.01)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=positive(int), default=1,
                   help="torch CPU threads (default 1: Warp's CPU kernels run one thread and the torch work is small)")
    return p


def main(argv: list[str] | None = None) -> dict:
    return train(parser().parse_args(argv))


if __name__ == "__main__":
    main()
