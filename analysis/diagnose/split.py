"""How a record is split into a fitting part and a judging part.

A fixed split in time (first 60 % fit, last 40 % judged) puts the judging part on whatever the record
has at its end: on a near-fault record that is a quiet coda, where every model looks bad relative to a
tiny signal. Interleaved blocks give each part its share of the strong motion wherever it is. The model
is always simulated over the whole record (its state runs on through the other part's blocks), so a
judged block is predicted from the inputs alone, never from measured states: the judgment is a true
out-of-sample prediction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: target block length; blocks of a few fundamental periods keep a record's strong part in both halves
BLOCK_S = 0.5
MIN_BLOCKS = 8
MAX_BLOCKS = 40


@dataclass(frozen=True)
class Split:
    """Boolean masks over the samples: fit (parameters estimated) and held (judged)."""

    fit: np.ndarray
    held: np.ndarray
    scheme: str
    block_samples: int

    @property
    def n_fit(self) -> int:
        return int(self.fit.sum())

    def describe(self, dt_s: float, ground: np.ndarray) -> dict:
        e = ground ** 2
        total = float(e.sum()) or 1.0
        return {"scheme": self.scheme, "block_s": round(self.block_samples * dt_s, 4),
                "n_blocks": int(np.ceil(len(self.fit) / self.block_samples)),
                "fit_s": round(self.n_fit * dt_s, 3), "heldout_s": round(int(self.held.sum()) * dt_s, 3),
                "heldout_ground_energy_share": round(float(e[self.held].sum()) / total, 3)}

    def last_held_start(self) -> int:
        """First sample of the last judged block (the report plots that stretch)."""
        idx = np.flatnonzero(self.held)
        if len(idx) == 0:
            return len(self.held)
        gaps = np.flatnonzero(np.diff(idx) > 1)
        return int(idx[gaps[-1] + 1]) if len(gaps) else int(idx[0])


def interleaved(n: int, dt_s: float) -> Split:
    """Alternate blocks (even: fit, odd: judged), about BLOCK_S long, at least MIN_BLOCKS of them."""
    n_blocks = int(np.clip(round(n * dt_s / BLOCK_S), MIN_BLOCKS, MAX_BLOCKS))
    n_blocks += n_blocks % 2
    block = max(1, n // n_blocks)
    k = np.arange(n) // block
    held = (k % 2) == 1
    return Split(~held, held, "interleaved blocks", block)


def leading(n: int, fraction: float) -> Split:
    """The first fraction fits, the rest is judged (only for records whose strong part runs throughout)."""
    n_fit = int(fraction * n)
    fit = np.arange(n) < n_fit
    return Split(fit, ~fit, f"leading {fraction:.0%} fit, rest judged", n_fit)


def make_split(n: int, dt_s: float, scheme: str = "interleaved", fit_fraction: float = 0.6) -> Split:
    return interleaved(n, dt_s) if scheme == "interleaved" else leading(n, fit_fraction)
