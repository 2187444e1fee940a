"""Trajectory plots (matplotlib, imported on first use, rendered off-screen with Agg)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_trajectories(path: Path | str, est: np.ndarray, gt: np.ndarray | None = None,
                      title: str = "trajectory") -> Path:
    """Top view (x, y) of the estimated trajectory (and the ground truth) as a PNG at ``path``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 7), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    if gt is not None:
        gt = np.asarray(gt)
        ax.plot(gt[:, 0, 3], gt[:, 1, 3], "k-", lw=1.5, label="ground truth")
    est = np.asarray(est)
    ax.plot(est[:, 0, 3], est[:, 1, 3], "r-", lw=1.2, label="estimate")
    ax.plot(est[:1, 0, 3], est[:1, 1, 3], "go", label="start")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    ax.set_title(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    return path
