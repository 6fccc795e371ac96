"""The identification chain: modes from the data, the thesis's GA around them, a least-squares polish.

What a ground-driven test can identify: M u'' + C u' + K u = -M 1 ag, divided by M, leaves only
M^-1 K and M^-1 C. So the stiffnesses are as right as the masses given (from the config's structure
or ``--masses``): scale every mass by c and every k comes out scaled by c. Measured damper forces
(load cells) add an input in newtons and are used when present.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import overload

import numpy as np
from scipy import signal

from analysis.design.nsga2 import NSGA2CE, compromise_index
from analysis.design.sysid_problem import SysidData, SysidProblem
from analysis.identify.frame_model import FrameInputs, frame_inputs, modes
from analysis.identify.modal import ModalEstimate, modal_peaks, stiffness_from_modes, uniform_stiffness
from analysis.identify.polish import Fit, polish

#: the GA searches k within this factor of the modal estimate, the polish within POLISH_K_FACTOR
GA_K_FACTOR = 2.0
POLISH_K_FACTOR = 5.0
ZETA_BOUNDS = (1e-4, 0.5)
#: smallest damping the zero padding is sized for, in the GA and in the polish
GA_PAD_MIN_ZETA = 0.01
POLISH_PAD_MIN_ZETA = 0.002
#: a fit whose mean acceleration NRMSE is above this does not describe the data
POOR_FIT_NRMSE = 0.3
#: ... and above this the polish is restarted from other starts
RETRY_NRMSE = 0.2
#: a record is fitted at no less than this many times the top of its excited band (and the highest peak)
DECIMATE_TO_BAND = 10.0
MIN_DECIMATED_SAMPLES = 1000
#: a written Rayleigh model vs the per-mode fit: warn beyond these
MODE_MISMATCH = 0.01
ZETA_MISMATCH = 0.3
#: the config gets one damping ratio per mode when that fit's mean acceleration NRMSE is below this
#: fraction of the Rayleigh fit's: a clear gain, not the noise-level wobble of one more free parameter
PER_MODE_GAIN = 0.7


@dataclass
class Identification:
    masses_kg: np.ndarray
    masses_from: str
    modal: ModalEstimate
    k_start_N_per_m: np.ndarray
    ga_k_N_per_m: np.ndarray
    ga_zeta: float
    rayleigh: Fit
    per_mode: Fit
    rayleigh_modes: tuple[int, int]
    pareto_size: int
    ga_F: np.ndarray                     # the GA's last population: objectives, ranks, the pick
    ga_rank: np.ndarray
    ga_best: int
    objective_names: tuple[str, ...]
    dt_s: float
    n_samples: int
    warnings: list[str] = field(default_factory=list)
    ga_at_bounds: list[str] = field(default_factory=list)
    fit_dt_s: float = 0.0                # the step the fit ran at (coarser when the record was decimated)
    damping_form: str = "rayleigh"       # what the system config holds: "rayleigh" or "modal" (per mode)

    @property
    def written(self) -> Fit:
        """The fit the system config holds (see damping_form)."""
        return self.per_mode if self.damping_form == "modal" else self.rayleigh

    @property
    def modes_hz(self) -> np.ndarray:
        return modes(self.masses_kg, self.per_mode.k_N_per_m)[0] / (2 * np.pi)

    def model_modes_hz(self) -> np.ndarray:
        return modes(self.masses_kg, self.written.k_N_per_m)[0] / (2 * np.pi)

    def to_json(self) -> dict:
        def r(v: np.ndarray, digits: int = 6) -> list[float]:
            return [float(f"{x:.{digits}g}") for x in np.asarray(v, float)]

        return {
            "modes_hz": r(self.modes_hz), "damping_ratios": r(self.per_mode.zeta_modes),
            "story_stiffness_N_per_m": r(self.written.k_N_per_m), "damping_ratio": float(f"{self.rayleigh.zeta:.6g}"),
            "rayleigh_modes": list(self.rayleigh_modes), "damping_form": self.damping_form,
            "masses_kg": r(self.masses_kg), "masses_from": self.masses_from,
            "identifiable": "stiffness per unit mass and damping ratios: the stiffnesses scale with the masses "
                            f"given ({self.masses_from})",
            "model": {"damping_form": self.damping_form, "modes_hz": r(self.model_modes_hz()),
                      "damping_ratios": r(self.written.zeta_modes), "accel_nrmse": r(self.written.nrmse, 4),
                      "disp_nrmse": None if self.written.disp_nrmse is None else r(self.written.disp_nrmse, 4)},
            "rayleigh_fit": {"story_stiffness_N_per_m": r(self.rayleigh.k_N_per_m),
                             "damping_ratio": float(f"{self.rayleigh.zeta:.6g}"),
                             "accel_nrmse": r(self.rayleigh.nrmse, 4)},
            "per_mode_fit": {"story_stiffness_N_per_m": r(self.per_mode.k_N_per_m),
                             "accel_nrmse": r(self.per_mode.nrmse, 4)},
            "transfer_function_peaks_hz": r(self.modal.freqs_hz, 5),
            "start_story_stiffness_N_per_m": r(self.k_start_N_per_m),
            "ga": {"story_stiffness_N_per_m": r(self.ga_k_N_per_m), "damping_ratio": float(f"{self.ga_zeta:.6g}"),
                   "pareto_size": self.pareto_size, "at_bounds": list(self.ga_at_bounds),
                   "search_k_factor": GA_K_FACTOR},
            "dt_s": self.dt_s, "n_samples": self.n_samples, "fit_rate_hz": round(1.0 / self.fit_dt_s, 6),
            "warnings": list(self.warnings),
        }


def identify_frame(data: SysidData, masses_kg: np.ndarray, masses_from: str, rayleigh_modes: tuple[int, int],
                   pop: int = 40, gen: int = 30, seed: int | None = 0,
                   progress: Callable[[NSGA2CE], None] | None = None) -> Identification:
    """Modal peaks -> stiffness start -> NSGA-II CE (Rayleigh zeta) -> least squares (Rayleigh, per mode)."""
    m = np.asarray(masses_kg, float)
    n = len(m)
    est = modal_peaks(data.ground_accel_mps2, data.accel_mps2, data.dt_s, n)
    warnings = list(est.warnings)
    dt_s, n_samples = data.dt_s, len(data.ground_accel_mps2)
    data = decimated(data, est)
    k0 = stiffness_from_modes(m, est)
    zeta0 = float(np.median(est.zetas)) if len(est.zetas) else 0.02
    w1 = modes(m, k0)[0][0]
    # the GA pads for a decay time from the rough half-power zeta (floored: the padding is what costs);
    # the polish pads again from the GA's zeta, which is better known
    inputs = frame_inputs(data.ground_accel_mps2, data.dt_s, 1.0 / (max(zeta0 / 2, GA_PAD_MIN_ZETA) * w1),
                          data.force_N, data.force_stories)
    ga_zeta_range = (max(zeta0 / 5, 1e-3), min(zeta0 * 5, 0.3))
    problem = SysidProblem(m, data, inputs, k0, GA_K_FACTOR, ga_zeta_range, rayleigh_modes)
    start = np.append(np.log(k0), np.log(np.clip(zeta0, *ga_zeta_range)))
    rng = np.random.default_rng(seed)
    initial = problem.xl + rng.random((pop, n + 1)) * (problem.xu - problem.xl)
    initial[0] = start  # the modal estimate is one of the first generation
    ga = NSGA2CE(problem, pop_size=pop, n_gen=gen, seed=seed, initial_X=initial)
    popn = ga.run(progress)
    front = np.flatnonzero(popn.rank == 0)
    best = int(front[compromise_index(popn.F[front], "sum")])
    x = popn.X[best]
    k_ga, zeta_ga = problem.parameters(x)
    # the GA's box is only where the search starts: a pick at its edge is reported (ga.at_bounds), and
    # only a polished value at the polish's wider bound is a warning
    edge = np.minimum(x - problem.xl, problem.xu - x) < 0.01 * (problem.xu - problem.xl)
    ga_at_bounds = [nm for nm, e in zip([f"k{j + 1}" for j in range(n)] + ["zeta"], edge, strict=True) if e]
    k_bounds = (k0 / POLISH_K_FACTOR, k0 * POLISH_K_FACTOR)
    w1 = modes(m, k_ga)[0][0]
    inputs = frame_inputs(data.ground_accel_mps2, data.dt_s, 1.0 / (max(zeta_ga / 2, POLISH_PAD_MIN_ZETA) * w1),
                          data.force_N, data.force_stories)
    ray = polish(data, inputs, m, k_ga, np.array([zeta_ga]), k_bounds, ZETA_BOUNDS, rayleigh_modes)
    if float(np.mean(ray.nrmse)) > RETRY_NRMSE:
        ray, k_bounds = _restart(data, inputs, m, est, ray, k_bounds, zeta_ga, rayleigh_modes, warnings)
    per = polish(data, inputs, m, ray.k_N_per_m, ray.zeta_modes, k_bounds, ZETA_BOUNDS, None)
    for label, fit in (("Rayleigh-damped", ray), ("per-mode damped", per)):
        if fit.at_bounds:
            warnings.append(f"{label} fit: {', '.join(fit.at_bounds)} at the search bound (k within "
                            f"x{POLISH_K_FACTOR:g} of the modal estimate, zeta {ZETA_BOUNDS[0]:g}.."
                            f"{ZETA_BOUNDS[1]:g}); "
                            "the value is not identified: check the masses and the columns")
    form = damping_form(ray, per)
    written = per if form == "modal" else ray
    if float(np.mean(written.nrmse)) > POOR_FIT_NRMSE:
        warnings.append(f"the identified frame explains the data poorly (acceleration NRMSE "
                        f"{', '.join(f'{v:.3g}' for v in written.nrmse)} per floor): the structure is not a "
                        "shear frame with these masses, or a column is not what its name says")
    ident = Identification(m, masses_from, est, k0, k_ga, zeta_ga, ray, per, rayleigh_modes, int(front.size),
                           popn.F, popn.rank, best, problem.objective_names, dt_s, n_samples, warnings,
                           ga_at_bounds, data.dt_s, form)
    if form == "rayleigh":
        _compare_models(ident)
    return ident


def damping_form(rayleigh: Fit, per_mode: Fit) -> str:
    """'modal' when one ratio per mode explains the data clearly better than Rayleigh damping does."""
    if per_mode.at_bounds:
        return "rayleigh"  # a ratio at its search bound is not identified: do not write it
    return "modal" if float(np.mean(per_mode.nrmse)) < PER_MODE_GAIN * float(np.mean(rayleigh.nrmse)) else "rayleigh"


def decimated(data: SysidData, est: ModalEstimate) -> SysidData:
    """The record at a lower rate when it was sampled far above what the test excited.

    Every channel goes through the same linear-phase anti-alias FIR (resample_poly), so the ground
    to floor relation is kept; a 5 kHz record of a frame excited to 25 Hz then costs what a 200 Hz
    one does, and the noise above the band leaves with the samples.
    """
    top_hz = max(est.band_hz[1], 1.5 * float(np.max(est.freqs_hz, initial=0.0)))
    q = int(1.0 / (data.dt_s * DECIMATE_TO_BAND * top_hz)) if top_hz > 0 else 1
    q = min(q, len(data.ground_accel_mps2) // MIN_DECIMATED_SAMPLES)
    if q < 2:
        return data

    @overload
    def down(x: np.ndarray) -> np.ndarray: ...

    @overload
    def down(x: np.ndarray | None) -> np.ndarray | None: ...

    def down(x: np.ndarray | None) -> np.ndarray | None:
        return None if x is None else np.ascontiguousarray(signal.resample_poly(x, 1, q, axis=0))

    return SysidData(data.dt_s * q, down(data.ground_accel_mps2), down(data.accel_mps2), down(data.disp_m),
                     down(data.force_N), data.force_stories)


def _restart(data: SysidData, inputs: FrameInputs, m: np.ndarray, est: ModalEstimate, fit: Fit,
             k_bounds: tuple[np.ndarray, np.ndarray], zeta: float, rayleigh_modes: tuple[int, int],
             warnings: list[str]) -> tuple[Fit, tuple[np.ndarray, np.ndarray]]:
    """Polish again from uniform stiffnesses with mode 1 at each peak (and below the lowest); keep the best.

    Peaks mislead on short records (a few cycles of the slowest mode, still ringing at the end):
    a spurious or a missed peak gives a start in another basin of the sample-by-sample error.
    """
    starts = [uniform_stiffness(m, f) for f in (*est.freqs_hz, 0.5 * est.freqs_hz.min(initial=2.0))]
    best, best_bounds = fit, k_bounds
    for k_start in starts:
        bounds = (np.minimum(k_bounds[0], k_start / POLISH_K_FACTOR),
                  np.maximum(k_bounds[1], k_start * POLISH_K_FACTOR))
        alt = polish(data, inputs, m, k_start, np.array([zeta]), bounds, ZETA_BOUNDS, rayleigh_modes)
        if np.mean(alt.nrmse) < np.mean(best.nrmse):
            best, best_bounds = alt, bounds
    if best is not fit:
        warnings.append("the transfer-function peaks gave a poor start (acceleration NRMSE "
                        f"{np.mean(fit.nrmse):.3g}); the fit restarted from uniform stiffnesses and reached "
                        f"{np.mean(best.nrmse):.3g}: a longer record that ends at rest, and masses in the right "
                        "ratios, give a surer start")
    return best, best_bounds


def _compare_models(ident: Identification) -> None:
    """Say where a Rayleigh-damped system config cannot hold what the per-mode fit found."""
    f_model, f_data = ident.model_modes_hz(), ident.modes_hz
    z_model, z_data = ident.rayleigh.zeta_modes, ident.per_mode.zeta_modes
    bad = [r for r in range(len(f_data))
           if abs(f_model[r] / f_data[r] - 1) > MODE_MISMATCH or abs(z_model[r] / z_data[r] - 1) > ZETA_MISMATCH]
    if bad:
        ident.warnings.append(
            "the system config holds Rayleigh damping (zeta in modes "
            f"{ident.rayleigh_modes[0]} and {ident.rayleigh_modes[1]}), which cannot match mode(s) "
            + ", ".join(f"{r + 1} ({f_data[r]:.3g} Hz, zeta {z_data[r]:.3g} measured vs {z_model[r]:.3g})"
                        for r in bad))


def rayleigh_pair(n_floors: int, configured: tuple[int, int] | None = None) -> tuple[int, int]:
    """The two modes Rayleigh damping is fitted to: the config's, else 1 and min(3, n)."""
    if configured is not None and max(configured) <= n_floors:
        return configured
    return (1, min(3, n_floors))

