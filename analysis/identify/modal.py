"""Where the data say the modes are: peaks of the measured transfer functions, then stiffnesses to match.

The starting point of the identification comes from the record, not from a range fixed around one
building: the H1 estimate (smoothed cross-spectrum over auto-spectrum) from the ground to each floor's
relative acceleration has its quadrature (imaginary) part peaking at the modes, and there it is the
mode shape times its participation; the half-power width gives a rough damping. Then, with the masses known, the story
stiffnesses whose modes match those peaks (and whose shapes match) are found by least squares
from several starts (a shear chain's inverse eigenproblem has more than one root).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import signal
from scipy.optimize import least_squares

from analysis.half_power import half_power_zeta
from analysis.identify.frame_model import modes

#: only frequencies where the ground-to-floor coherence (mean over floors) exceeds this are searched
MIN_COHERENCE = 0.5
#: ... and where the ground's PSD is within this ratio of its peak (the band the test excited)
MIN_GROUND_PSD_RATIO = 1e-3
#: a peak this far below the strongest (quadrature power) is noise
MIN_PEAK_RATIO = 1e-3
PEAK_SPACING_RESOLUTIONS = 2.0
ZETA_FALLBACK = 0.02
#: half-width (bins of the 2x zero-padded record transform) of the spectral smoothing
SMOOTH_BINS = 3
#: the inverse eigenproblem searches stiffness within this factor of the uniform start ...
K_RANGE = 30.0
#: ... and is trusted only if it matches the peaks to this rms log error (else a uniform start)
MAX_MODE_MISMATCH = 0.05
ZETA_CLIP = (0.002, 0.2)


@dataclass
class ModalEstimate:
    freqs_hz: np.ndarray                 # (n_found,) ascending
    zetas: np.ndarray                    # (n_found,) half-power estimates (rough)
    shapes: np.ndarray                   # (n_floors, n_found) unit-norm, largest entry positive
    resolution_hz: float
    band_hz: tuple[float, float]
    warnings: list[str] = field(default_factory=list)


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, float)
    v = v / (np.linalg.norm(v) or 1.0)
    return v if v[np.argmax(np.abs(v))] >= 0 else -v


def transfer_functions(ground: np.ndarray, accel: np.ndarray,
                       dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """(f_hz, H_rel (nf, n) ground -> relative floor acceleration, mean coherence, ground PSD, resolution Hz).

    One transform of the whole record, zero-padded to twice its length, with the cross- and
    auto-spectra smoothed over a few bins (Daniell): a test starts and ends at rest, so the whole
    record holds each mode's full response; Welch segments shorter than a lightly damped mode's
    ring-down cut it apart and bias H1 exactly at the resonances (coherence drops there).
    """
    N = len(ground)
    nfft = 2 * N
    X = np.fft.rfft(ground, nfft)
    f = np.fft.rfftfreq(nfft, dt_s)
    kernel = np.ones(2 * SMOOTH_BINS + 1)

    def smooth(v: np.ndarray) -> np.ndarray:
        return np.convolve(v, kernel, mode="same")

    pxx = smooth(np.abs(X) ** 2)
    H, coh = [], []
    for j in range(accel.shape[1]):
        Y = np.fft.rfft(accel[:, j], nfft)
        pxy, pyy = smooth(np.conj(X) * Y), smooth(np.abs(Y) ** 2)
        H.append(pxy / np.where(pxx > 0, pxx, np.inf) - 1.0)
        coh.append(np.abs(pxy) ** 2 / np.where(pxx * pyy > 0, pxx * pyy, np.inf))
    return f, np.column_stack(H), np.mean(coh, axis=0), pxx, (2 * SMOOTH_BINS + 1) / (nfft * dt_s)


def modal_peaks(ground: np.ndarray, accel: np.ndarray, dt_s: float, n_modes: int) -> ModalEstimate:
    """The n_modes most prominent transfer-function peaks in the coherent band."""
    f, H, coh, pxx, df = transfer_functions(ground, accel, dt_s)
    # the quadrature part: each mode's response is imaginary at its own frequency, so peaks sit at
    # the modes even for heavily damped ones (|H| of an acceleration peaks above the mode)
    power = np.sum(np.imag(H) ** 2, axis=1)
    # excited and coherent: above the noise floor of the ground's spectrum (a few-segment coherence
    # of pure noise often exceeds 0.5) and coherent with the floors
    usable = (coh > MIN_COHERENCE) & (f >= df) & (pxx > MIN_GROUND_PSD_RATIO * np.max(pxx))
    warnings: list[str] = []
    if not usable.any():
        return ModalEstimate(np.array([]), np.array([]), np.zeros((accel.shape[1], 0)), df, (0.0, 0.0),
                             ["the floors are not coherent with the ground at any frequency: no modes found"])
    band = (float(f[usable][0]), float(f[usable][-1]))
    logp = np.log(np.where(usable, power, np.min(power[usable])) + 1e-30)
    # a peak is a mode if it stands out (prominence, in log) and is not down in the noise far below
    # the strongest mode (where the low-frequency end of a relative acceleration lives)
    # (and two peaks closer than a few resolution widths are one mode's peak split by noise ripple)
    spacing = max(1, int(round(PEAK_SPACING_RESOLUTIONS * df / (f[1] - f[0]))))
    idx, _ = signal.find_peaks(logp, prominence=0.5, height=np.log(MIN_PEAK_RATIO * np.max(power[usable])),
                               distance=spacing)
    idx = idx[usable[idx]]
    prom = signal.peak_prominences(logp, idx)[0] if len(idx) else np.array([])
    keep = np.sort(idx[np.argsort(prom)[::-1][:n_modes]])
    freqs, zetas, shapes = [], [], []
    for i in keep:
        freqs.append(_refine_peak(f, logp, i))
        zetas.append(_half_power_zeta(f, power, i))
        shapes.append(_unit(np.imag(H[i])))
    if len(keep) < n_modes:
        warnings.append(f"the transfer functions show {len(keep)} of {n_modes} modes in "
                        f"{band[0]:.3g}-{band[1]:.3g} Hz (the coherent band); the others start from a uniform guess")
    return ModalEstimate(np.array(freqs), np.array(zetas), np.array(shapes).T.reshape(accel.shape[1], -1), df,
                         band, warnings)


def _refine_peak(f: np.ndarray, logp: np.ndarray, i: int) -> float:
    """Parabolic interpolation of the log power around bin i."""
    if 0 < i < len(f) - 1:
        a, b, c = logp[i - 1], logp[i], logp[i + 1]
        den = a - 2 * b + c
        if den < 0:
            return float(f[i] + 0.5 * (a - c) / den * (f[1] - f[0]))
    return float(f[i])


def _half_power_zeta(f: np.ndarray, power: np.ndarray, i: int) -> float:
    zeta = half_power_zeta(f, np.sqrt(power), i)
    return ZETA_FALLBACK if zeta is None else float(np.clip(zeta, *ZETA_CLIP))


def stiffness_from_modes(masses_kg: np.ndarray, est: ModalEstimate, seed: int = 0) -> np.ndarray:
    """Story stiffnesses whose modes (and shapes) match the peaks; uniform from mode 1 if none were found."""
    m = np.asarray(masses_kg, float)
    n = len(m)
    unit_w1 = modes(m, np.ones(n))[0][0]
    f1 = est.freqs_hz[0] if len(est.freqs_hz) else 1.0
    k_uniform = np.full(n, (2 * np.pi * f1 / unit_w1) ** 2)
    if len(est.freqs_hz) == 0:
        return k_uniform
    w_target = 2 * np.pi * est.freqs_hz
    found = len(w_target)

    def resid(logk: np.ndarray) -> np.ndarray:
        w, phi = modes(m, np.exp(logk))
        # which model modes the peaks are: the closest ones in log frequency
        pick = np.array([int(np.argmin(np.abs(np.log(np.maximum(w, 1e-12) / wt)))) for wt in w_target])
        r = [np.log(w[pick] / w_target)]
        for c in range(found):
            shape = _unit(phi[:, pick[c]] * (phi[:, pick[c]] @ m))
            r.append(0.3 * (shape - est.shapes[:, c]))
        return np.concatenate(r)

    rng = np.random.default_rng(seed)
    lo, hi = np.log(k_uniform) - np.log(K_RANGE), np.log(k_uniform) + np.log(K_RANGE)
    starts = [np.log(k_uniform)] + [np.log(k_uniform) + rng.uniform(-1.0, 1.0, n) for _ in range(7)]
    fits = [least_squares(resid, s, bounds=(lo, hi)) for s in starts]
    best = min(fits, key=lambda r: r.cost)
    if np.sqrt(np.mean(best.fun[:found] ** 2)) > MAX_MODE_MISMATCH:
        return k_uniform  # the peaks are not the modes of any shear frame with these masses
    return np.exp(best.x)


def uniform_stiffness(masses_kg: np.ndarray, first_mode_hz: float) -> np.ndarray:
    """Equal story stiffnesses that put mode 1 at first_mode_hz (a start when the peaks mislead)."""
    m = np.asarray(masses_kg, float)
    return np.full(len(m), (2 * np.pi * first_mode_hz / modes(m, np.ones(len(m)))[0][0]) ** 2)
