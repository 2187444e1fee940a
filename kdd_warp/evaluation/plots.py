"""Trajectory and map plots (matplotlib, imported on first use, rendered off-screen with Agg)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

MAP_PLOT_POINTS = 300_000  # the map's top view draws at most this many points (an even subsample)


def _figure():
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 7), dpi=100)
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot(1, 1, 1)


def _decorate(fig, ax, title: str):
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.set_title(title)
    fig.tight_layout()
    return fig


def _save(fig, ax, path: Path | str, title: str) -> Path:
    path = Path(path)
    _decorate(fig, ax, title).savefig(path, format="png")
    return path


def plot_trajectories(path: Path | str, est: np.ndarray, gt: np.ndarray | None = None, title: str = "trajectory",
                      align: str = "se3") -> Path:
    """:func:`trajectory_figure` as a PNG at ``path``."""
    path = Path(path)
    trajectory_figure(est, gt, title, align).savefig(path, format="png")
    return path


def trajectory_figure(est: np.ndarray, gt: np.ndarray | None = None, title: str = "trajectory", align: str = "se3"):
    """Top view (x, y) of the estimated trajectory ``[M, 4, 4]`` (a matplotlib ``Figure``). With the ground truth
    (``[M, 4, 4]``) the estimate is aligned onto it (``align``, as the ATE) and coloured by its position error, as
    evo's APE plot; the ground truth is drawn over it (black, dashed) so both show where they coincide, and the title
    ends with the ATE."""
    from matplotlib.collections import LineCollection

    from .metrics import aligned_position_errors

    fig, ax = _figure()
    est = np.asarray(est)
    if gt is not None and len(gt) >= 2:
        gt = np.asarray(gt)
        xyz, err, _ = aligned_position_errors(gt, est, align)
        segments = np.stack([xyz[:-1, :2], xyz[1:, :2]], axis=1)
        line = LineCollection(segments, cmap="jet", lw=3.0, label=f"estimate ({align}-aligned)", zorder=2)
        line.set_array(0.5 * (err[:-1] + err[1:]))
        ax.add_collection(line)
        ax.plot(gt[:, 0, 3], gt[:, 1, 3], "--", color="black", lw=1.2, label="ground truth", zorder=3)
        fig.colorbar(line, ax=ax, shrink=0.8, label="position error (APE) [m]")
        ax.autoscale_view()
        start = xyz[:1]
        title = f"{title}: ATE {np.sqrt(np.mean(err**2)):.3f} m ({align}-aligned)"
    else:
        ax.plot(est[:, 0, 3], est[:, 1, 3], "r-", lw=1.2, label="estimate")
        start = est[:1, :3, 3]
    ax.plot(start[:, 0], start[:, 1], "go", label="start", zorder=4)
    ax.legend(loc="best")
    return _decorate(fig, ax, title)


def plot_map(path: Path | str, points: np.ndarray, poses: np.ndarray | None = None, title: str = "map") -> Path:
    """Top view PNG at ``path`` of map points ``[N, 3]`` (at most :data:`MAP_PLOT_POINTS`, coloured by height) and
    the trajectory ``[M, 4, 4]`` when given."""
    fig, ax = _figure()
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if points.shape[0] > MAP_PLOT_POINTS:
        points = points[:: -(-points.shape[0] // MAP_PLOT_POINTS)]
    if points.shape[0]:
        low, high = np.percentile(points[:, 2], [2, 98])
        dots = ax.scatter(points[:, 0], points[:, 1], c=points[:, 2], s=0.5, cmap="viridis", vmin=low, vmax=high,
                          linewidths=0, rasterized=True)
        fig.colorbar(dots, ax=ax, shrink=0.8, label="z [m]")
    if poses is not None and len(poses):
        poses = np.asarray(poses)
        ax.plot(poses[:, 0, 3], poses[:, 1, 3], "r-", lw=1.0, label="trajectory")
        ax.legend(loc="best")
    return _save(fig, ax, path, f"{title} ({points.shape[0]} points shown)")
