"""The shear frame's response to measured inputs, computed in the frequency domain.

Why not the plant's time stepping: a sampled record is a band-limited signal (the acquisition's
anti-alias filter), and between samples the plant assumes a first-order hold. At 120 Hz with a
40 Hz mode that hold distorts the input by ~30 % at the mode and biases damping and stiffness. In
the frequency domain the relation A(w) = H(w) Ag(w) of the sampled, anti-aliased channels is exact
below Nyquist, and the common anti-alias filter cancels out because every channel went through it.

The model: M u'' + C u' + K u = -M 1 ag + L f (u relative to the ground, f the measured damper forces
on the floor above their story), classical damping given per mode, so each mode is a 2nd-order
filter: q_r = phi_r^T (-M 1 Ag + L F) / (w_r^2 - w^2 + 2 j zeta_r w_r w). The record is zero-padded
long enough for the slowest mode to decay (circular convolution would otherwise wrap its ringing to
the start), so the prediction is the response from rest, like a test that starts at rest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import fft, linalg

#: the padding lets the slowest mode decay by e^-PAD_TIME_CONSTANTS (0.25 %) before it wraps around
PAD_TIME_CONSTANTS = 6.0


@dataclass(frozen=True)
class FrameInputs:
    """The measured inputs, transformed once: ground acceleration and (optionally) damper forces."""

    dt_s: float
    n_samples: int
    n_fft: int
    omega_rad_s: np.ndarray              # (nf,) bin frequencies
    ground: np.ndarray                   # (nf,) spectrum of the de-meaned ground acceleration
    force: np.ndarray                    # (nf, nd) spectra of the damper forces (nd may be 0)
    force_stories: tuple[int, ...]       # 1-based story of each force


def frame_inputs(ground_accel_mps2: np.ndarray, dt_s: float, slowest_decay_s: float,
                 force_N: np.ndarray | None = None, force_stories: tuple[int, ...] = ()) -> FrameInputs:
    """Spectra of the inputs on a grid padded by PAD_TIME_CONSTANTS x slowest_decay_s."""
    n = len(ground_accel_mps2)
    pad = int(np.ceil(PAD_TIME_CONSTANTS * slowest_decay_s / dt_s))
    n_fft = fft.next_fast_len(n + min(max(pad, n // 4), 1 << 22), real=True)
    ag = np.asarray(ground_accel_mps2, float)
    ground = fft.rfft(ag - ag.mean(), n_fft)
    nd = len(force_stories)
    force = (fft.rfft(np.asarray(force_N, float), n_fft, axis=0) if nd
             else np.zeros((len(ground), 0), complex))
    omega = 2 * np.pi * fft.rfftfreq(n_fft, dt_s)
    return FrameInputs(dt_s, n, n_fft, omega, ground, force, tuple(force_stories))


def stiffness_matrix(k_N_per_m: np.ndarray) -> np.ndarray:
    k = np.asarray(k_N_per_m, float)
    n = len(k)
    K = np.diag(k + np.append(k[1:], 0.0))
    idx = np.arange(n - 1)
    K[idx, idx + 1] = K[idx + 1, idx] = -k[1:]
    return K


def modes(masses_kg: np.ndarray, k_N_per_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undamped circular frequencies (ascending) and mass-normalized mode shapes (columns)."""
    w2, phi = linalg.eigh(stiffness_matrix(k_N_per_m), np.diag(np.asarray(masses_kg, float)))
    return np.sqrt(np.maximum(w2, 0.0)), phi


def rayleigh_zetas(w_rad_s: np.ndarray, zeta: float, rayleigh_modes: tuple[int, int]) -> np.ndarray:
    """Per-mode damping ratios of C = a M + b K with `zeta` in the two (1-based) modes."""
    wi, wj = w_rad_s[rayleigh_modes[0] - 1], w_rad_s[rayleigh_modes[1] - 1]
    a, b = 2 * zeta * wi * wj / (wi + wj), 2 * zeta / (wi + wj)
    return a / (2 * w_rad_s) + b * w_rad_s / 2


def predict(inputs: FrameInputs, masses_kg: np.ndarray, k_N_per_m: np.ndarray,
            zeta_modes: np.ndarray, with_disp: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """(absolute floor accelerations, floor displacements relative to the ground or None), each (N, n)."""
    m = np.asarray(masses_kg, float)
    n = len(m)
    w, phi = modes(m, k_N_per_m)
    om = inputs.omega_rad_s[:, None]
    load = -(phi.T @ m)[None, :] * inputs.ground[:, None]              # (nf, modes)
    if inputs.force_stories:
        L = np.zeros((n, len(inputs.force_stories)))
        for j, s in enumerate(inputs.force_stories):
            L[s - 1, j] = 1.0
            if s >= 2:
                L[s - 2, j] = -1.0
        load = load + inputs.force @ (phi.T @ L).T
    q = load / (w**2 - om**2 + 2j * np.asarray(zeta_modes) * w * om)
    U = q @ phi.T                                                         # (nf, floors)
    A = -(om**2) * U + inputs.ground[:, None]
    N = inputs.n_samples
    accel = fft.irfft(A, inputs.n_fft, axis=0)[:N]
    disp = fft.irfft(U, inputs.n_fft, axis=0)[:N] if with_disp else None
    return accel, disp
