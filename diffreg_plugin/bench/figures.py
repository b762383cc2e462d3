"""PNG figures of the 3D benchmark and the demo (matplotlib, imported on first use).

Figures are drawn on ``matplotlib.figure.Figure`` objects with the Agg canvas directly, never
through ``pyplot``: no global backend or state is changed, and nothing needs a display.

- :func:`bar_chart`: the main metric of every row, one group of bars per test set, error bars
  = the spread over seeds.
- :func:`correspondences`: a registration seen from one side: source and target clouds side
  by side with the matches drawn between them (green = correct under the ground truth).
- :func:`trajectory`: the matching matrix after each sampling step, next to the host's matrix
  and the ground truth, rows and columns ordered so that true matches lie on the diagonal.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Optional, Sequence

import numpy as np

from diffreg_plugin._io import atomic_path

__all__ = ["bar_chart", "correspondences", "trajectory"]

_HINT = "figures need matplotlib: pip install 'diffreg-plugin[bench3d]' (or pip install matplotlib)"


def _figure(width: float, height: float):
    """A Figure with an Agg canvas (no pyplot, no global backend change)."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:
        raise ImportError(f"{_HINT} ({err})") from err
    fig = Figure(figsize=(width, height), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Any, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, bbox_inches="tight")
    return path


def bar_chart(result: Dict[str, Any], path: Path) -> Path:
    """Bar chart of the main metric per row and test set of a ``registration3d.run`` result.

    Args:
        result: the result dict (``sets``, ``labels``, ``task``, ``seeds``).
        path: the PNG to write.

    Returns:
        ``path``.
    """
    from diffreg_plugin.bench.runners.registration3d import ROWS, metric_columns

    main = metric_columns(result["task"])[0]
    sets = list(result["sets"])
    fig = _figure(1.6 + 1.5 * len(ROWS), 4.2)
    ax = fig.add_subplot(1, 1, 1)
    width = 0.8 / max(1, len(sets))
    x = np.arange(len(ROWS))
    for k, name in enumerate(sets):
        rows = result["sets"][name]["rows"]
        mean = [rows[r]["mean"][main] or 0.0 for r in ROWS]
        spread = [rows[r]["spread"][main] or 0.0 for r in ROWS]
        bars = ax.bar(x + (k - (len(sets) - 1) / 2) * width, mean, width, yerr=spread,
                      capsize=3, label=name)  # fmt: skip
        for bar, value in zip(bars, mean):
            ax.annotate(f"{value:.2f}", (bar.get_x() + bar.get_width() / 2, bar.get_height()),
                        ha="center", va="bottom", fontsize=7)  # fmt: skip
    ax.set_xticks(x)
    ax.set_xticklabels([result["labels"][r] for r in ROWS], rotation=20, ha="right", fontsize=8)
    ax.set_ylabel(main)
    ax.set_ylim(0, 1.05)
    seeds = result["seeds"]
    ax.set_title(
        f"{result['task']}: {main} per row (mean over seeds {seeds}"
        + (", error bar = std)" if len(seeds) > 1 else ")"),
        fontsize=9,
    )
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, path)


def _ortho(points: np.ndarray) -> np.ndarray:
    """A fixed oblique view (x right, z up, y tilted) of (P, 3) points -> (P, 2)."""
    a, b = np.radians(30.0), np.radians(20.0)
    view = np.array(
        [[np.cos(a), np.sin(a), 0.0], [-np.sin(a) * np.sin(b), np.cos(a) * np.sin(b), np.cos(b)]]
    )
    return points @ view.T


def correspondences(
    panels: Sequence[Dict[str, Any]], path: Path, title: Optional[str] = None
) -> Path:
    """Matches between two clouds, one panel per entry, drawn side by side.

    Args:
        panels: dicts with ``src`` (P, 3), ``tgt`` (Q, 3) (the clouds), ``src_match`` (K, 3),
            ``tgt_match`` (K, 3) (the matched points), ``correct`` (K,) bool and ``title``.
            The target is shifted right of the source.
        path: the PNG to write.
        title: the figure's title.

    Returns:
        ``path``.
    """
    cols = 2 if len(panels) % 2 == 0 else min(3, len(panels))  # pairs of panels side by side
    rows = int(np.ceil(len(panels) / cols))
    fig = _figure(4.6 * cols, 3.4 * rows)
    for k, panel in enumerate(panels):
        ax = fig.add_subplot(rows, cols, k + 1)
        src, tgt = _ortho(np.asarray(panel["src"])), _ortho(np.asarray(panel["tgt"]))
        shift = np.array([src[:, 0].max() - tgt[:, 0].min() + 0.3, 0.0]) if len(src) else 0.0
        tgt = tgt + shift
        ax.scatter(src[:, 0], src[:, 1], s=2, c="tab:blue", alpha=0.4, linewidths=0)
        ax.scatter(tgt[:, 0], tgt[:, 1], s=2, c="tab:orange", alpha=0.4, linewidths=0)
        a = _ortho(np.asarray(panel["src_match"]).reshape(-1, 3))
        b = _ortho(np.asarray(panel["tgt_match"]).reshape(-1, 3)) + shift
        ok = np.asarray(panel["correct"], dtype=bool).reshape(-1)
        for good, colour in ((False, "tab:red"), (True, "tab:green")):
            sel = ok == good
            if sel.any():
                segs = np.stack([a[sel], b[sel]], 1)
                from matplotlib.collections import LineCollection

                ax.add_collection(LineCollection(segs, colors=colour, linewidths=0.6, alpha=0.7))
        ax.set_title(f"{panel.get('title', '')}\n{int(ok.sum())}/{len(ok)} correct", fontsize=8)
        ax.set_aspect("equal")
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def _gt_order(gt: np.ndarray) -> tuple:
    """Row and column orders that put the true matches of a 0/1 matrix on the diagonal first."""
    rows, cols = np.nonzero(gt)
    order_r = list(rows) + [i for i in range(gt.shape[0]) if i not in set(rows)]
    order_c = list(cols) + [j for j in range(gt.shape[1]) if j not in set(cols)]
    return np.asarray(order_r), np.asarray(order_c)


def trajectory(
    matrices: Sequence[np.ndarray],
    titles: Sequence[str],
    gt: np.ndarray,
    path: Path,
    title: Optional[str] = None,
) -> Path:
    """The matching matrix over the sampling steps, with rows/columns in ground-truth order.

    Args:
        matrices: (M, N) matrices in [0, 1] (e.g. the host's matrix, then the head's estimate
            after each step).
        titles: one title per matrix.
        gt: (M, N) 0/1 ground truth, shown last; its matches define the order.
        path: the PNG to write.
        title: the figure's title.

    Returns:
        ``path``.
    """
    order_r, order_c = _gt_order(np.asarray(gt) > 0)
    shown = list(matrices) + [np.asarray(gt, dtype=float)]
    names = list(titles) + ["ground truth"]
    fig = _figure(2.3 * len(shown) + 0.6, 2.8)
    for k, (mat, name) in enumerate(zip(shown, names)):
        ax = fig.add_subplot(1, len(shown), k + 1)
        m = np.asarray(mat, dtype=float)[order_r][:, order_c]
        vmax = max(float(m.max()), 1e-6)
        ax.imshow(m, cmap="magma", vmin=0.0, vmax=vmax, interpolation="nearest")
        ax.set_title(name, fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)
