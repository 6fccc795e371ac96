"""Membership functions in NumPy, MATLAB semantics (used to build output grids and as a reference).

The numba kernel in ``fis.compiled`` has its own scalar copy of the same formulas; tests check the two
agree. MATLAB's edge cases are kept: trimf/trapmf with a vertical side (a == b) are 1 at the corner.
"""

from __future__ import annotations

import numpy as np

#: type codes shared with the compiled kernel
MF_CODES: dict[str, int] = {"gaussmf": 0, "gbellmf": 1, "trimf": 2, "trapmf": 3, "constant": 4, "linear": 5}


def gaussmf(x: np.ndarray, sigma: float, c: float) -> np.ndarray:
    return np.exp(-((x - c) ** 2) / (2.0 * sigma * sigma))


def gbellmf(x: np.ndarray, a: float, b: float, c: float) -> np.ndarray:
    return 1.0 / (1.0 + np.abs((x - c) / a) ** (2.0 * b))


def trimf(x: np.ndarray, a: float, b: float, c: float) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    y = np.zeros_like(x)
    if a != b:
        m = (a < x) & (x < b)
        y[m] = (x[m] - a) / (b - a)
    if b != c:
        m = (b < x) & (x < c)
        y[m] = (c - x[m]) / (c - b)
    y[x == b] = 1.0
    return y


def trapmf(x: np.ndarray, a: float, b: float, c: float, d: float) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    y1 = np.ones_like(x)
    y1[x < a] = 0.0
    if a != b:
        m = (a <= x) & (x < b)
        y1[m] = (x[m] - a) / (b - a)
    y2 = np.ones_like(x)
    y2[x > d] = 0.0
    if c != d:
        m = (c < x) & (x <= d)
        y2[m] = (d - x[m]) / (d - c)
    return np.minimum(y1, y2)


def evaluate_mf(mf_type: str, params: tuple[float, ...], x: np.ndarray) -> np.ndarray:
    """Membership degree of ``x`` (any shape) for an input-style MF given by MATLAB name and params."""
    x = np.asarray(x, dtype=float)
    if mf_type == "gaussmf":
        return gaussmf(x, *params)
    if mf_type == "gbellmf":
        return gbellmf(x, *params)
    if mf_type == "trimf":
        return trimf(x, *params)
    if mf_type == "trapmf":
        return trapmf(x, *params)
    raise ValueError(f"no membership curve for MF type {mf_type!r}")
