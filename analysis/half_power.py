"""The half-power bandwidth of a resonance peak: the rough damping ratio identification and diagnosis start from."""

from __future__ import annotations

import numpy as np


def half_power_band(f_hz: np.ndarray, mag: np.ndarray, i: int) -> tuple[float, float, bool]:
    """Frequencies where |H| first falls to |H[i]|/sqrt(2) either side of peak i, linearly interpolated.

    The third value is False when the curve reaches an end of the band before falling that far (the band
    then ends at the data's edge and the width is only a lower bound).
    """
    half = mag[i] / np.sqrt(2.0)
    lo = i
    while lo > 0 and mag[lo] > half:
        lo -= 1
    hi = i
    while hi < len(mag) - 1 and mag[hi] > half:
        hi += 1
    inside = lo > 0 and hi < len(mag) - 1
    f_lo = float(np.interp(half, [mag[lo], mag[lo + 1]], [f_hz[lo], f_hz[lo + 1]])) if lo + 1 < len(mag) else f_hz[lo]
    f_hi = float(np.interp(half, [mag[hi], mag[hi - 1]], [f_hz[hi], f_hz[hi - 1]])) if hi > 0 else f_hz[hi]
    return f_lo, f_hi, inside


def half_power_zeta(f_hz: np.ndarray, mag: np.ndarray, i: int) -> float | None:
    """Damping ratio (f_hi - f_lo) / (2 f_peak), or None when the band runs off the data."""
    f_lo, f_hi, inside = half_power_band(f_hz, mag, i)
    if not inside or f_hz[i] <= 0:
        return None
    return (f_hi - f_lo) / (2.0 * f_hz[i])
