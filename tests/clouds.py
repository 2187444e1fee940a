"""Point clouds for tests and benchmarks: random, clustered, duplicated, and a LiDAR-like 64-beam scan."""

from __future__ import annotations

import numpy as np


def uniform(n: int, seed: int = 0, extent: float = 10.0, offset: float = 0.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.uniform(-extent / 2, extent / 2, (n, 3)) + offset).astype(np.float32)


def clustered(n: int, seed: int = 0, clusters: int = 8, spread: float = 0.2, extent: float = 10.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-extent / 2, extent / 2, (clusters, 3))
    return (centres[rng.integers(0, clusters, n)] + rng.normal(0, spread, (n, 3))).astype(np.float32)


def with_duplicates(n: int, seed: int = 0) -> np.ndarray:
    """Half the points are exact copies of others."""
    p = uniform(n - n // 2, seed, extent=4.0)
    rng = np.random.default_rng(seed + 1)
    return np.concatenate([p, p[rng.integers(0, len(p), n // 2)]])


def slab(n: int, seed: int = 0, size: float = 100.0, height: float = 3.0) -> np.ndarray:
    """Uniform in a ``size × size × height`` slab (the GPU neighbour benchmark)."""
    rng = np.random.default_rng(seed)
    return (rng.uniform(0, 1, (n, 3)) * np.array([size, size, height]) - np.array([size / 2, size / 2, 0])).astype(
        np.float32
    )


def lidar_scan(
    seed: int = 0, beams: int = 64, columns: int = 1875, origin=(0.0, 0.0, 0.0), max_range: float = 100.0
) -> np.ndarray:
    """A 64-beam scan (HDL-64E-like elevations) of a ground plane and a wavy ring of walls with boxes."""
    rng = np.random.default_rng(seed)
    elev = np.deg2rad(np.linspace(2.0, -24.9, beams))[:, None]
    az = np.linspace(-np.pi, np.pi, columns, endpoint=False)[None, :] + rng.uniform(0, 2 * np.pi)
    phase = rng.uniform(0, 2 * np.pi, 3)
    wall = 22.0 + 9.0 * np.sin(3 * az + phase[0]) + 5.0 * np.sin(7 * az + phase[1])
    wall = np.where(np.sin(11 * az + phase[2]) > 0.7, wall * 0.45, wall)  # boxes in front of the walls
    horizontal = wall / np.cos(elev)
    ground = np.where(elev < 0, 1.73 / np.maximum(np.sin(-elev), 1e-9), np.inf)
    rng_m = np.minimum(horizontal, ground) + rng.normal(0, 0.01, (beams, columns))
    keep = rng_m < max_range
    x = rng_m * np.cos(elev) * np.cos(az)
    y = rng_m * np.cos(elev) * np.sin(az)
    z = rng_m * np.sin(elev)
    pts = np.stack([x[keep], y[keep], z[keep]], axis=1) + np.asarray(origin)
    return pts.astype(np.float32)


def ring_sweep(n: int = 600, seed: int = 0) -> np.ndarray:
    """A scan in firing order: points a few cm apart around a ring; ``[n, 4]`` float32 x, y, z, reflectance."""
    rng = np.random.default_rng(seed)
    angle = np.linspace(0, 2 * np.pi, n, endpoint=False)
    r = 10 + np.sin(5 * angle) + rng.normal(0, 0.01, n)
    return np.stack([r * np.cos(angle), r * np.sin(angle), -1.7 + 0.01 * rng.normal(size=n),
                     rng.uniform(0, 1, n)], 1).astype(np.float32)
