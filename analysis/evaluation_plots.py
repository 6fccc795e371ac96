"""Figures of an evaluation table: a heat map of J relative to the better passive case, and J bars."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from analysis.evaluation import J_NAMES, EvaluationTable


def _excitations(table: EvaluationTable) -> list[tuple[str, float]]:
    seen: list[tuple[str, float]] = []
    for c in table.cases:
        if (c.record, c.pga_gal) not in seen:
            seen.append((c.record, c.pga_gal))
    return seen


def _matrix(table: EvaluationTable, value: str) -> np.ndarray:
    rows = _excitations(table)
    M = np.full((len(rows), len(J_NAMES)), np.nan)
    for c in table.cases:
        v = c.controller / c.best_passive if value == "ratio" else getattr(c, value)
        M[rows.index((c.record, c.pga_gal)), J_NAMES.index(c.J)] = v
    return M


def heat_map(table: EvaluationTable, path: Path) -> Path:
    """J / min(J_off, J_on) per case: below 0.99 (blue) is a win over both passive cases by 1 %."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = _excitations(table)
    M = _matrix(table, "ratio")
    fig, ax = plt.subplots(figsize=(6, 0.45 * len(rows) + 1.5))
    span = max(0.05, float(np.nanmax(np.abs(M - 1))))
    im = ax.imshow(M, cmap="RdBu_r", vmin=1 - span, vmax=1 + span, aspect="auto")
    for i in range(M.shape[0]):
        for j in range(M.shape[1]):
            ax.text(j, i, f"{M[i, j]:.3f}", ha="center", va="center", fontsize=8)
    ax.set_xticks(range(len(J_NAMES)), J_NAMES)
    ax.set_yticks(range(len(rows)), [f"{r} {p:g} gal" for r, p in rows])
    s = table.shares()
    both, both_1pct = s["beats_both_passive_share"], s["beats_both_passive_share_1pct"]
    ax.set_title(f"{table.controller} on {table.system}: J / best passive\n"
                 f"beats both {both:.0%} (1 % margin {both_1pct:.0%})", fontsize=9)
    fig.colorbar(im, ax=ax)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def bars(table: EvaluationTable, path: Path) -> Path:
    """J1..J4 of the controller beside passive-on (passive-off is the line at 1), one panel per J."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = _excitations(table)
    ctrl, on = _matrix(table, "controller"), _matrix(table, "passive_on")
    fig, axes = plt.subplots(len(J_NAMES), 1, figsize=(8, 9), sharex=True)
    x = np.arange(len(rows))
    for j, ax in enumerate(axes):
        ax.bar(x - 0.2, ctrl[:, j], 0.4, label=table.controller)
        ax.bar(x + 0.2, on[:, j], 0.4, label="passive-on")
        ax.axhline(1.0, color="k", lw=0.8, label="passive-off")
        ax.set_ylabel(J_NAMES[j])
    axes[0].legend(fontsize=7, ncol=3)
    axes[-1].set_xticks(x, [f"{r}\n{p:g}" for r, p in rows], fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
