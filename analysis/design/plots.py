"""Pareto-front plots of a GA run: every pair of objectives, the population coloured by front rank.

Built on ``matplotlib.figure.Figure`` with the Agg canvas (no pyplot state, headless-safe), one PNG
per call, like ``analysis.plots``.
"""

from __future__ import annotations

from itertools import combinations
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

DPI = 110
#: rank 1, 2, 3, 4, >= 5
RANK_COLOURS = ("tab:red", "tab:green", "tab:orange", "tab:blue", "tab:gray")
MAX_RANK_COLOURS = len(RANK_COLOURS)


def pareto_pairs(F: np.ndarray, rank: np.ndarray, names: tuple[str, ...], path: Path, title: str = "",
                 chosen: int | None = None, history: list[np.ndarray] | None = None) -> Path:
    """Scatter of every objective pair; rank 1 (non-dominated) in red; the chosen individual starred.

    history (objectives of the first front per generation, optional) is drawn faintly underneath so
    the plot shows how the front moved.
    """
    pairs = list(combinations(range(F.shape[1]), 2))
    cols = min(3, len(pairs))
    rows = int(np.ceil(len(pairs) / cols))
    fig = Figure(figsize=(4.2 * cols, 3.6 * rows), layout="constrained")
    shown_rank = np.minimum(rank, MAX_RANK_COLOURS - 1)
    for n, (i, j) in enumerate(pairs):
        ax = fig.add_subplot(rows, cols, n + 1)
        if history:
            H = np.vstack(history)
            ax.scatter(H[:, i], H[:, j], s=6, c="0.85", label="earlier generations")
        for k in range(MAX_RANK_COLOURS - 1, -1, -1):
            sel = shown_rank == k
            if not sel.any():
                continue
            colour = RANK_COLOURS[k]
            label = f"rank {k + 1}" if k < MAX_RANK_COLOURS - 1 else f"rank >= {MAX_RANK_COLOURS}"
            ax.scatter(F[sel, i], F[sel, j], s=18, color=colour, label=label, edgecolors="none")
        if chosen is not None:
            ax.scatter([F[chosen, i]], [F[chosen, j]], marker="*", s=160, color="crimson", label="chosen")
        ax.set_xlabel(names[i])
        ax.set_ylabel(names[j])
        ax.grid(True, alpha=0.3)
        ax.ticklabel_format(useOffset=False)  # converged fronts span tiny ranges; offsets made labels unreadable
        ax.tick_params(labelsize=7)
        ax.locator_params(nbins=5)
        if n == 0:
            ax.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=DPI)
    return path
