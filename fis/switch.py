"""Outputs that switch: the command is the output range's upper end when the FIS output reaches the threshold.

Why a switch: a centroid output lives in the middle of its range and never commands the damper fully on
or off, while the observer-based laws (Lyapunov, clipped-optimal) are bang-bang. A NaN FIS output stays
NaN, so the runtime's guard takes its safe state instead of a silent "off".

``apply_switches`` is the Python step; ``switch_outputs`` the same rule on ``switch_array``'s table for compiled
callers (the HIL loop's tick, ``runtime.fused_tick``).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from fis.model import FIS

#: (output index, threshold_V, off value = range lo, on value = range hi)
Switch = tuple[int, float, float, float]
#: the columns of a switch_array row: 1.0 when the output switches, its threshold, its off and on values
SW_ON, SW_THRESHOLD, SW_LO, SW_HI = range(4)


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


def switch_array(table: list[Switch], n_outputs: int) -> np.ndarray:
    """switch_table as an (n_outputs, 4) float64 array (SW_* columns; a row of zeros: that output does not switch)."""
    a = np.zeros((n_outputs, 4))
    for j, threshold, lo, hi in table:
        a[j] = (1.0, threshold, lo, hi)
    return a


@nb.njit(inline="always")
def switch_outputs(y: np.ndarray, table: np.ndarray, out: np.ndarray) -> None:
    """apply_switches on a switch_array: out = y, each switching output its on/off value (a NaN stays NaN)."""
    for j in range(out.shape[0]):
        v = y[j]
        out[j] = v
        if table[j, SW_ON] != 0.0:
            if v >= table[j, SW_THRESHOLD]:
                out[j] = table[j, SW_HI]
            elif v < table[j, SW_THRESHOLD]:
                out[j] = table[j, SW_LO]
