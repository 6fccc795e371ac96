"""Outputs that switch: the command is the output range's upper end when the FIS output reaches the threshold.

Why a switch: a centroid output lives in the middle of its range and never commands the damper fully on
or off, while the observer-based laws (Lyapunov, clipped-optimal) are bang-bang. A NaN FIS output stays
NaN, so the runtime's guard takes its safe state instead of a silent "off".
"""

from __future__ import annotations

import numpy as np

from fis.model import FIS

#: (output index, threshold_V, off value = range lo, on value = range hi)
Switch = tuple[int, float, float, float]


def switch_table(fis: FIS) -> list[Switch]:
    """The switching outputs of a FIS (empty when none switches)."""
    return [(j, float(v.switch_threshold_V), v.range[0], v.range[1]) for j, v in enumerate(fis.outputs)
            if v.switch_threshold_V is not None]


def apply_switches(y: np.ndarray, table: list[Switch], out: np.ndarray) -> np.ndarray:
    """out = y with each switching output replaced by its on/off value (no allocation)."""
    out[:] = y
    for j, threshold, lo, hi in table:
        if y[j] >= threshold:
            out[j] = hi
        elif y[j] < threshold:
            out[j] = lo
    return out
