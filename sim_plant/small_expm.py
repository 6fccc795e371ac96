"""Matrix exponential of small matrices (the Van Loan blocks of a 3-6 DOF structure), in plain loops.

Why not scipy.linalg.expm: for 8-12 x 8-12 matrices its fixed cost per call (argument checks, BLAS calls,
and with a threaded BLAS the hand-off between threads, which grows with the machine's load) is hundreds of
times the arithmetic, which plain compiled loops do in a few microseconds. System
identification (one discretization per individual per generation) and the diagnosis fits (thousands
of candidate structures) call it in loops; the plant's own one-off discretization keeps scipy's expm.
Checked against scipy in tests/unit/test_diagnose_model.py and tests/unit/test_sysid.py.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _matmul(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    n, m, q = A.shape[0], A.shape[1], B.shape[1]
    C = np.zeros((n, q))
    for i in range(n):
        for k in range(m):
            a = A[i, k]
            if a != 0.0:
                for j in range(q):
                    C[i, j] += a * B[k, j]
    return C


@njit(cache=True)
def small_expm(M: np.ndarray) -> np.ndarray:
    """e^M by scaling (to an infinity norm <= 0.5) and squaring of a Taylor series run to round-off."""
    n = M.shape[0]
    norm = 0.0
    for i in range(n):
        row = 0.0
        for j in range(n):
            row += abs(M[i, j])
        norm = max(norm, row)
    squarings = 0
    while norm > 0.5:
        norm *= 0.5
        squarings += 1
    A = M / (2.0 ** squarings)
    E = np.eye(n)
    term = np.eye(n)
    for k in range(1, 30):
        term = _matmul(term, A) / k
        E += term
        if np.max(np.abs(term)) < 1e-17:
            break
    for _ in range(squarings):
        E = _matmul(E, E)
    return E
