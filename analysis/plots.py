"""Plotting helpers shared by the CLI commands (time histories, hysteresis loops, sweeps).

Figures are built with ``matplotlib.figure.Figure`` on the Agg canvas, never through pyplot, so
importing this module neither picks a GUI backend nor touches global pyplot state (safe from any
thread and in headless CI). Every function writes one PNG and returns its path.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from analysis.simulation import Response

DPI = 110


def _save(fig: Figure, path: Path) -> Path:
    """Render fig to path (creating the directory) with the Agg canvas."""
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=DPI)
    return path


def story_velocity_mps(response: Response, story: int) -> np.ndarray:
    """Drift velocity of a story (floor s minus floor s-1; the ground for story 1)."""
    v = response.vel_mps
    return v[:, story - 1] - (v[:, story - 2] if story >= 2 else 0.0)


def time_histories(response: Response, path: Path, reference: Response | None = None,
                   title: str = "") -> Path:
    """Drift, absolute acceleration, voltage and damper force against time (reference dashed)."""
    n, nd = response.drift_m.shape[1], response.force_N.shape[1]
    fig = Figure(figsize=(10, 2.2 * (2 + (2 if nd else 0))))
    axes = fig.subplots(4 if nd else 2, 1, sharex=True)
    t = response.t_s
    for i in range(n):
        line = axes[0].plot(t, response.drift_m[:, i] * 1e3, lw=0.8, label=f"story {i + 1}")[0]
        axes[1].plot(t, response.accel_mps2[:, i], lw=0.8, color=line.get_color(), label=f"floor {i + 1}")
        if reference is not None:
            axes[0].plot(reference.t_s, reference.drift_m[:, i] * 1e3, lw=0.6, ls="--", color=line.get_color())
            axes[1].plot(reference.t_s, reference.accel_mps2[:, i], lw=0.6, ls="--", color=line.get_color())
    axes[0].set_ylabel("drift (mm)")
    axes[1].set_ylabel("abs. accel (m/s$^2$)")
    if nd:
        for j, name in enumerate(response.damper_names):
            axes[2].plot(t, response.cmd_V[:, j], lw=0.8, label=f"damper {name}")
            axes[3].plot(t, response.force_N[:, j] / 1e3, lw=0.8, label=f"damper {name}")
        axes[2].set_ylabel("command (V)")
        axes[3].set_ylabel("force (kN)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("time (s)")
    ref = f"; dashed: {reference.controller}" if reference is not None else ""
    fig.suptitle(f"{title or response.controller}{ref}")
    fig.tight_layout()
    return _save(fig, path)


def hysteresis(response: Response, stories: Sequence[int], path: Path, title: str = "") -> Path:
    """Per damper: force vs drift and force vs drift velocity (the MR damper's two loops)."""
    nd = len(stories)
    fig = Figure(figsize=(10, 3.6 * max(nd, 1)))
    axes = np.atleast_2d(fig.subplots(max(nd, 1), 2, squeeze=False))
    for j, story in enumerate(stories):
        name = response.damper_names[j] if j < len(response.damper_names) else str(j)
        f_kN = response.force_N[:, j] / 1e3
        axes[j, 0].plot(response.drift_m[:, story - 1] * 1e3, f_kN, lw=0.6)
        axes[j, 0].set_xlabel(f"story {story} drift (mm)")
        axes[j, 1].plot(story_velocity_mps(response, story) * 1e2, f_kN, lw=0.6)
        axes[j, 1].set_xlabel(f"story {story} drift velocity (cm/s)")
        for ax in axes[j]:
            ax.set_ylabel(f"damper {name} force (kN)")
            ax.grid(alpha=0.3)
    fig.suptitle(title or f"hysteresis, {response.controller}")
    fig.tight_layout()
    return _save(fig, path)


def sweep_plot(volts_V: np.ndarray, J: np.ndarray, path: Path, best_drift_V: float, best_accel_V: float,
               title: str = "") -> Path:
    """J1..J4 against the passive voltage, with the best voltages for drift (J1) and accel (J2) marked."""
    fig = Figure(figsize=(7, 4.5))
    ax = fig.subplots()
    for c, label in enumerate(("J1 peak drift", "J2 peak accel", "J3 RMS drift", "J4 RMS accel")):
        ax.plot(volts_V, J[:, c], marker="o", ms=3, label=label)
    ax.axvline(best_drift_V, color="C0", ls=":", lw=1, label=f"best drift {best_drift_V:.1f} V")
    ax.axvline(best_accel_V, color="C1", ls=":", lw=1, label=f"best accel {best_accel_V:.1f} V")
    ax.set_xlabel("passive voltage (V)")
    ax.set_ylabel("J (relative to passive-off)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title or "passive-voltage sweep")
    fig.tight_layout()
    return _save(fig, path)
