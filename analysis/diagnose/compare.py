"""Channel-by-channel comparison of measured data with a model run, in system-identification terms.

NRMSE per channel, Welch spectra, transfer functions ground -> floor (H1) with coherence, modes
picked from those transfer functions (half-power damping), and residual tests: the residual's
autocorrelation and its cross-correlation with the inputs, with the usual +-z/sqrt(N) bounds (Ljung,
System Identification, ch. 16). Residual tests run on a decimated residual (the band of interest is
below ~50 Hz; at 1 kHz every lag of a colored residual would sit outside the bounds).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy import signal

from analysis.half_power import half_power_band

if TYPE_CHECKING:
    from sim_plant.structure import ShearBuilding

Z99 = 2.576


def noise_sigma(x: np.ndarray) -> float:
    """White-noise level from second differences (MAD): robust to the smooth signal underneath."""
    d2 = np.diff(np.asarray(x, dtype=float), 2)
    if len(d2) == 0:
        return 0.0
    return float(np.median(np.abs(d2 - np.median(d2))) / 0.6745 / np.sqrt(6.0))


def nrmse(meas: np.ndarray, pred: np.ndarray) -> float:
    """RMS error over the measured channel's standard deviation."""
    sd = float(np.std(meas))
    return float(np.sqrt(np.mean((meas - pred) ** 2)) / sd) if sd > 0 else 0.0


def mean_nrmse(meas: dict[str, np.ndarray], pred: dict[str, np.ndarray], sl: slice | np.ndarray) -> float:
    return float(np.mean([nrmse(meas[c][sl], pred[c][sl]) for c in meas]))


def welch(x: np.ndarray, fs: float, nperseg_s: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    n = int(min(len(x), max(64, nperseg_s * fs)))
    return signal.welch(x, fs=fs, nperseg=n)


def transfer(u: np.ndarray, y: np.ndarray, fs: float,
             nperseg_s: float = 4.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(f, H1 = Puy/Puu, coherence) of output y to input u (segments zero-padded x8 to place peaks)."""
    n = int(min(len(u) // 2, max(64, nperseg_s * fs)))
    f, puu = signal.welch(u, fs=fs, nperseg=n, nfft=8 * n)
    _, puy = signal.csd(u, y, fs=fs, nperseg=n, nfft=8 * n)
    _, coh = signal.coherence(u, y, fs=fs, nperseg=n, nfft=8 * n)
    return f, puy / np.maximum(puu, 1e-30), coh


@dataclass(frozen=True)
class Mode:
    frequency_hz: float
    damping_ratio: float


def pick_modes(f: np.ndarray, H: np.ndarray, f_lo: float = 0.3, f_hi: float = 40.0, n_max: int = 6) -> list[Mode]:
    """Peaks of |H| with half-power damping; peaks below 10 % of the largest are ignored."""
    mag = np.abs(H)
    band = (f >= f_lo) & (f <= f_hi)
    if not band.any():
        return []
    idx = np.flatnonzero(band)
    peaks, _ = signal.find_peaks(mag[idx], prominence=0.1 * mag[idx].max())
    modes = []
    for p in sorted(peaks, key=lambda i: -mag[idx][i])[:n_max]:
        k = idx[p]
        f_lo_hp, f_hi_hp, _ = half_power_band(f, mag, k)
        modes.append(Mode(float(f[k]), float((f_hi_hp - f_lo_hp) / (2 * f[k]))))
    return sorted(modes, key=lambda m: m.frequency_hz)


def decimation(fs: float, band_hz: float = 50.0) -> int:
    return max(1, int(fs / (2.5 * band_hz)))


def xcorr(a: np.ndarray, b: np.ndarray, max_lag: int) -> np.ndarray:
    """Normalized cross-correlation r_ab(tau), tau = -max_lag..max_lag (b lags a for tau > 0)."""
    a = (a - a.mean()) / (a.std() or 1.0)
    b = (b - b.mean()) / (b.std() or 1.0)
    n = len(a)
    out = np.empty(2 * max_lag + 1)
    for i, tau in enumerate(range(-max_lag, max_lag + 1)):
        if tau >= 0:
            out[i] = np.dot(a[tau:], b[: n - tau]) / n
        else:
            out[i] = np.dot(a[: n + tau], b[-tau:]) / n
    return out


@dataclass
class ResidualTest:
    channel: str
    lags: np.ndarray
    auto: np.ndarray
    cross: dict[str, np.ndarray]
    bound: float
    fraction_outside_auto: float
    max_cross: dict[str, tuple[float, float]]   # input -> (max |r|, lag s)


def residual_test(channel: str, resid: np.ndarray, inputs: dict[str, np.ndarray], fs: float,
                  max_lag_s: float = 0.5) -> ResidualTest:
    """Autocorrelation (lags 1..L) and cross-correlation with each input, on a decimated residual."""
    q = decimation(fs)
    r = signal.decimate(resid, q, zero_phase=True) if q > 1 else resid
    ins = {k: (signal.decimate(v, q, zero_phase=True) if q > 1 else v) for k, v in inputs.items()}
    fs_d = fs / q
    L = max(5, int(max_lag_s * fs_d))
    lags = np.arange(-L, L + 1) / fs_d
    auto = xcorr(r, r, L)
    bound = Z99 / np.sqrt(len(r))
    cross = {k: xcorr(r, u, L) for k, u in ins.items() if np.std(u) > 0}
    outside = float(np.mean(np.abs(auto[L + 1:]) > bound))
    mx = {k: (float(np.max(np.abs(c))), float(lags[int(np.argmax(np.abs(c)))])) for k, c in cross.items()}
    return ResidualTest(channel, lags, auto, cross, float(bound), outside, mx)



def structure_modes(structure: ShearBuilding) -> list[Mode]:
    """Damped modes of a structure model (eigenvalues of its continuous state matrix, no dampers)."""
    lam = np.linalg.eigvals(structure.continuous(()).A)
    lam = lam[lam.imag > 0]
    return sorted((Mode(float(abs(x) / (2 * np.pi)), float(-x.real / abs(x))) for x in lam),
                  key=lambda m: m.frequency_hz)
