"""The noise floor a residual is judged against: sensor noise plus measured-input noise through the model.

Sensor noise: the median of the residual's power spectrum over the band above the model's modes (a
median over frequency ignores the narrow peaks of lightly damped high modes that a second-difference
estimate would count as noise). Input noise: the ground (and load-cell) channels are measured with
noise too, and that noise drives the model; its effect on each channel is measured by running the
nominal model once more with the inputs' own noise added. The floor is the sum of the two variances, so
a right model scores about 1 per channel (J = 1) whatever the inputs' noise.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from scipy import signal

from analysis.diagnose.compare import noise_sigma

if TYPE_CHECKING:
    from analysis.diagnose.model import Context, Variant
    from sim_plant.structure import ShearBuilding

#: band of the spectral noise estimate: above this multiple of the model's top mode, below this part of fs
ABOVE_TOP_MODE = 1.5
BELOW_NYQUIST = 0.45
MIN_BINS = 8


def spectral_sigma(x: np.ndarray, fs: float, f_lo: float) -> float:
    """White-noise sigma from the median PSD over [f_lo, 0.45 fs]; second differences when that band is thin."""
    n = len(x)
    nper = int(min(256, max(32, n // 8)))
    f, p = signal.welch(x - np.mean(x), fs=fs, nperseg=nper)
    band = (f >= f_lo) & (f <= BELOW_NYQUIST * fs)
    if band.sum() < MIN_BINS:
        return noise_sigma(x)
    return float(np.sqrt(np.median(p[band]) * fs / 2.0))


def top_mode_hz(structure: ShearBuilding) -> float:
    w = np.linalg.eigvals(structure.continuous(()).A)
    return float(np.max(np.abs(w))) / (2 * np.pi)


def propagated_sigma(ctx: Context, variant: Variant, base: dict[str, np.ndarray],
                     predict: Callable[[Context, Variant], dict[str, np.ndarray]], seed: int = 0) -> dict[str, float]:
    """Std of each channel's change when the measured inputs get their own noise once more."""
    fs = 1.0 / ctx.dt_s
    f_lo = ABOVE_TOP_MODE * top_mode_hz(variant.structure)
    rng = np.random.default_rng(seed)
    noisy = copy.copy(ctx)
    f_in = max(f_lo, 0.25 * fs)  # the inputs carry signal up to their own band edge
    sg = spectral_sigma(ctx.ground, fs, f_in)
    noisy.ground = ctx.ground + sg * rng.standard_normal(len(ctx.ground))
    if ctx.force is not None:  # ctx.forced: the measured forces drive the dampers (force is None otherwise)
        sf = np.array([spectral_sigma(ctx.force[:, j], fs, f_in) for j in range(ctx.force.shape[1])])
        noisy.force = ctx.force + sf * rng.standard_normal(ctx.force.shape)
    if ctx.has_cmd and ctx.cmd_sent.size and np.ptp(ctx.cmd_sent) > 0:  # a command read back through a DAQ
        sc = np.array([spectral_sigma(ctx.cmd_sent[:, j], fs, f_in) for j in range(ctx.cmd_sent.shape[1])])
        extra = sc * rng.standard_normal(ctx.cmd_sent.shape)
        noisy.cmd_sent = ctx.cmd_sent + extra
        d = ctx.system.command_delay_ticks
        n = extra.shape[0]
        noisy.cmd_arriving = ctx.cmd_arriving + (np.vstack([np.zeros((d, extra.shape[1])), extra[: n - d]]) if d
                                                 else extra)
    pred = predict(noisy, variant)
    return {c: float(np.std(pred[c] - base[c])) for c in base}
