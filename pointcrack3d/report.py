"""Pictures of clouds and detections (matplotlib, no screen needed).

Detections are drawn as in the paper's Fig. 4: the coloured cloud, with true-positive crack
points blue, false negatives red and false positives cyan.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

TP_COLOUR = (0.0, 0.25, 1.0)
FN_COLOUR = (1.0, 0.0, 0.0)
FP_COLOUR = (0.0, 0.9, 0.9)
TRACE_COLOUR = (1.0, 0.85, 0.0)


def view_axes(xyz: np.ndarray, max_points: int = 200_000) -> np.ndarray:
    """(3, 3) rows: two in-plane axes and the normal of the best-fit plane of ``xyz``.

    The picture looks along the normal, as a scanner facing the surface would.
    """
    sample = xyz[:: max(1, len(xyz) // max_points)]
    centred = sample - sample.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    u, v, w = vt
    if abs(v[2]) < abs(u[2]):  # keep "up" (z) on the picture's vertical axis where possible
        u, v = v, u
    if v[2] < 0:
        v = -v
    u = np.cross(v, w)
    return np.stack([u, v, w])


def render_cloud(
    path: str | Path,
    xyz: np.ndarray,
    rgb: np.ndarray | None = None,
    *,
    truth: np.ndarray | None = None,
    pred: np.ndarray | None = None,
    title: str = "",
    max_points: int = 400_000,
    seed: int = 0,
    traces: Sequence[tuple[int, Sequence[np.ndarray]]] | None = None,
) -> Path:
    """Write a PNG of the cloud seen along its surface normal.

    Args:
        path: Output PNG.
        xyz: (N, 3) coordinates.
        rgb: (N, 3) uint8 colours, or None for grey.
        truth: (N,) bool true crack points, or None.
        pred: (N,) bool predicted crack points, or None. With ``truth`` the points are
            coloured TP / FN / FP; alone, predicted points are blue.
        title: Figure title.
        max_points: Random subsample drawn at most (crack points always drawn).
        seed: Seed of that subsample.
        traces: (crack id, its traces (m, 3) each) per crack, drawn as lines with the id at
            the middle of the main trace, or None.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(xyz)
    keep = np.ones(n, dtype=bool)
    if n > max_points:
        keep = np.random.default_rng(seed).random(n) < max_points / n
        for mask in (truth, pred):
            if mask is not None:
                keep |= mask
    idx = np.flatnonzero(keep)
    axes = view_axes(xyz)
    p = (xyz[idx] - xyz[idx].mean(axis=0)) @ axes.T
    colour = (rgb[idx] / 255.0) if rgb is not None else np.full((idx.size, 3), 0.6)
    colour = colour.copy()
    layers = _layers(None if truth is None else truth[idx], None if pred is None else pred[idx])
    order = np.argsort(p[:, 2])  # draw far points first
    span = np.ptp(p[:, :2], axis=0).max() if idx.size else 1.0
    size = float(np.clip(1.5e5 / max(idx.size, 1), 0.05, 6.0))
    extent = np.ptp(p[:, :2], axis=0) if idx.size else np.ones(2)
    aspect = float(np.clip(extent[1] / max(extent[0], 1e-9), 0.3, 3.0))
    fig, ax = plt.subplots(figsize=(10, 10 * aspect), dpi=110)
    ax.set_facecolor("0.2")  # dark ground so that rock colours and gaps both show
    ax.scatter(p[order, 0], p[order, 1], c=colour[order], s=size, marker=".", linewidths=0)
    for mask, c, label in layers:
        if mask.any():
            ax.scatter(
                p[mask, 0],
                p[mask, 1],
                color=c,
                s=max(size, 0.5),
                marker=".",
                linewidths=0,
                label=f"{label} ({int(mask.sum())})",
            )
    if traces:
        _draw_traces(ax, traces, xyz[idx].mean(axis=0), axes)
    if layers:
        ax.legend(loc="upper right", markerscale=15, fontsize=9)
    ax.set_aspect("equal")
    ax.set_xlabel("m")
    ax.set_ylabel("m")
    ax.set_title(title or f"{n} points, {span:.1f} m across")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def _draw_traces(ax, traces, centre: np.ndarray, axes: np.ndarray) -> None:
    """Each crack's traces as lines, its id at the middle of its main trace."""
    for crack_id, lines in traces:
        for k, line in enumerate(lines):
            if len(line) < 2:
                continue
            p = (np.asarray(line) - centre) @ axes.T
            ax.plot(p[:, 0], p[:, 1], color=TRACE_COLOUR, lw=1.2 if k == 0 else 0.8)
            if k == 0:
                mid = p[len(p) // 2]
                ax.annotate(str(crack_id), (mid[0], mid[1]), color=TRACE_COLOUR, fontsize=8,
                            xytext=(3, 3), textcoords="offset points")  # fmt: skip


def _layers(truth: np.ndarray | None, pred: np.ndarray | None) -> list:
    """(points, colour, label) of each layer drawn over the cloud."""
    if truth is not None and pred is not None:
        return [
            (truth & ~pred, FN_COLOUR, "false negative"),
            (truth & pred, TP_COLOUR, "true positive"),
            (~truth & pred, FP_COLOUR, "false positive"),
        ]
    if pred is not None:
        return [(pred, TP_COLOUR, "detected crack")]
    if truth is not None:
        return [(truth, FN_COLOUR, "labelled crack")]
    return []
