"""One figure comparing the sequences of a batch (matplotlib, imported on first use, rendered off-screen with Agg)."""

from __future__ import annotations

from pathlib import Path

PANELS = (("fps", "frames/s"), ("kitti_translation_pct", "KITTI translation error [%]"),
          ("ate_rmse_m", "ATE RMSE [m]"), ("lost_frames", "lost frames"))


def plot_sequence_comparison(path: Path | str, rows: list[dict]) -> Path:
    """Horizontal bars, one row per sequence (``rows[i]["name"]``), one panel per figure of :data:`PANELS`; a
    missing figure (no ground truth) is left blank, and a sequence whose ``status`` is not ``"ok"`` is labelled with
    its status in red instead of bars. Written as a PNG at ``path``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    names = [str(r["name"]) for r in rows]
    fig = Figure(figsize=(4 * len(PANELS), 1.2 + 0.35 * max(len(rows), 1)), dpi=100)
    FigureCanvasAgg(fig)
    for k, (key, label) in enumerate(PANELS):
        ax = fig.add_subplot(1, len(PANELS), k + 1)
        for i, r in enumerate(rows):
            if r.get("status") != "ok":
                ax.text(0, i, f" {r.get('status')}", color="red", va="center", transform=ax.get_yaxis_transform())
            elif r.get(key) is not None:
                ax.barh(i, r[key], color="tab:blue")
                ax.text(r[key], i, f" {r[key]:.3g}", va="center", fontsize=8)
        ax.set_yticks(range(len(rows)), names if k == 0 else [""] * len(rows))
        ax.set_ylim(len(rows) - 0.5, -0.5)
        ax.set_xlim(left=0)
        ax.set_xlabel(label)
        ax.grid(True, axis="x", alpha=0.3)
    fig.suptitle(f"{len(rows)} sequences, {sum(r.get('status') == 'ok' for r in rows)} ok")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    return path
