"""The whole diagnosis: compare, fit every candidate extension, name the cause, measure the gain.

Data are split into interleaved blocks (``split.py``): even blocks fit each candidate's parameters,
odd blocks judge them, so both parts hold their share of the strong motion wherever it is in the
record. The judging statistic is the whitened held-out residual J (mean over channels of the mean
square residual over that channel's noise floor, ``noise.py``; J = 1 when the model explains
everything but the noise). A candidate wins when it has the lowest J + ``PENALTY_PER_PARAM`` x
(number of parameters), lowers J by at least ``MIN_IMPROVEMENT`` or ``EXCESS_FRACTION`` of J - 1,
whichever is larger, and also lowers the held-out NRMSE. When a winner leaves a misfit above the
noise, the library is fitted again on top of it and a second effect may be named (both ranked).

Verdicts: ``none`` only when the nominal model explains the judged channels down to the noise floor
(J <= 1 + ``TOL_EXPLAINED``); when no extension helps and the misfit is above the noise the verdict is
``unexplained``, with the channels, the band and the residual's whiteness as evidence.

With every damper's force (and command) measured the structure and the damper are judged apart: the
structure is driven by the measured forces and judged on the floors' channels (``cause``); the damper
law gets its own verdict from the force it predicts from the command and the simulated motion
(``damper``). Without forces, one verdict covers both.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np

import analysis.diagnose.compare as compare
from analysis.diagnose.candidates import Candidate, Evaluator, frame_identification, library, refine, screen
from analysis.diagnose.model import Context, Variant
from analysis.diagnose.split import Split, make_split
from analysis.measured_data import MeasuredData
from core.errors import DataError
from sim_plant.plant import System

FIT_FRACTION = 0.6
MIN_IMPROVEMENT = 0.1
PENALTY_PER_PARAM = 0.005
#: ... or this fraction of the base model's excess over the noise (J_base - 1), whichever is larger
EXCESS_FRACTION = 0.1
#: a second effect must remove most of what the first one left above the noise (a model family that fits
#: the first effect only roughly leaves a colored misfit that other extensions can take half of)
SECOND_EXCESS_FRACTION = 0.75
#: model (non-sensor) candidates that get the full least-squares fit after screening
N_REFINE = 4
#: J <= 1 + this on the judged blocks: the model explains the data down to the noise floor
TOL_EXPLAINED = 0.3
#: a record shorter than this many fundamental periods (or samples) cannot be judged
MIN_PERIODS = 2.5
MIN_SAMPLES = 200
#: acceleration records peaking below this (m/s^2) are taken for g; a floor below 1/G_RATIO of the others too
G_PEAK_MPS2 = 0.2
G_RATIO = 5.0


@dataclass
class Judgment:
    """One verdict on one set of channels (the structure's, the damper's, or all of them)."""

    cause: str
    winners: list[Candidate]
    ev: Evaluator
    ranked: list[dict]
    none_cost: float
    none_nrmse: float
    final_cost: float
    final_nrmse: float
    final_pred: dict[str, np.ndarray]
    final_variant: Variant
    unexplained: dict | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def top(self) -> Candidate | None:
        return self.winners[0] if self.winners else None

    def gain(self) -> dict:
        b, a = self.none_nrmse, self.final_nrmse
        return {"metric": "nrmse", "before": round(b, 5), "after": round(a, 5),
                "improvement": round(1.0 - a / b, 4) if b > 0 else 0.0,
                "whitened_before": round(self.none_cost, 4), "whitened_after": round(self.final_cost, 4)}

    def findings(self) -> list[dict]:
        return [{"cause": w.cause, "location": w.location, "parameters": w.report(w.fitted),
                 "whitened_after": round(w.holdout_cost, 4)} for w in self.winners]

    def effects(self) -> list[str]:
        return [e for w in self.winners for e in w.effects(w.x)]


@dataclass
class Diagnosis:
    cause: str
    location: str | None
    frequency_hz: float | None
    parameters: dict
    evidence: str
    ranked: list[dict]
    gain: dict
    effects: list[str]
    comparison: dict
    ctx: Context
    evaluator: Evaluator | SimpleNamespace
    winner: Candidate | None
    extended_pred: dict[str, np.ndarray]
    n_fit: int
    seconds: float
    warnings: list[str] = field(default_factory=list)
    findings: list[dict] = field(default_factory=list)
    damper: dict | None = None
    judging: str = ""
    unexplained: dict | None = None
    #: every named extension, the structure's then the damper's (the extended config is built from them)
    all_winners: list[Candidate] = field(default_factory=list)

    def to_json(self) -> dict:
        return {"cause": self.cause, "location": self.location, "frequency_hz": self.frequency_hz,
                "parameters": self.parameters, "evidence": self.evidence, "ranked": self.ranked, "gain": self.gain,
                "findings": self.findings, "damper": self.damper, "judging": self.judging,
                "unexplained": self.unexplained, "extension_effects": self.effects, "comparison": self.comparison,
                "warnings": self.warnings, "seconds": round(self.seconds, 2)}


def diagnose(system: System, data: MeasuredData, force_hold: str = "zoh", fit_fraction: float = FIT_FRACTION,
             identify: bool = True, split: str = "interleaved") -> Diagnosis:
    """Diagnose data against system; identify=False skips the frame identification (report only).

    split: "interleaved" (default) or "leading" (the first fit_fraction fits, the rest is judged).
    """
    t0 = time.perf_counter()
    ctx = Context(system, data, force_hold)
    _check_judgeable(ctx)
    sp = make_split(data.n_samples, ctx.dt_s, split, fit_fraction)
    apart = ctx.forced and ctx.has_cmd
    if ctx.forced:
        struct_ch = [c for c in ctx.channels if not c.startswith("damper_")]
        S = judge(ctx, sp, struct_ch, "structure")
    else:
        S = judge(ctx, sp, list(ctx.channels), "joint")
    D = None
    if apart:
        base = ctx.nominal().with_(structure=S.final_variant.structure, ground_scale=S.final_variant.ground_scale)
        D = judge(ctx, sp, [c for c in ctx.channels if c.startswith("damper_")], "damper", nominal=base)
    judging = ("structure and damper judged apart: the measured damper forces drive the structure (cause, on "
               "the floors' channels); the damper law predicts the measured force (damper)" if apart else
               "structure driven by the measured damper forces; no commands, so the damper law is not judged"
               if ctx.forced else "structure and damper judged together (no measured damper forces)"
               if ctx.system.n_dampers else "structure without dampers")
    ev_all = _merged(ctx, S, D)
    comparison = summarize(ev_all, ev_all.final, sp)
    comparison["mode"] = judging
    top = S.top
    ext_structure = S.final_variant.structure
    comparison["modes_nominal_model"] = _modes(compare.structure_modes(ctx.system.structure))
    comparison["modes_extended_model"] = _modes(compare.structure_modes(ext_structure))
    if identify:
        ident = refine(S.ev, screen(S.ev, frame_identification(S.ev.nominal)))
        comparison["modes_identified"] = _modes(compare.structure_modes(ident.build(ident.x).structure))
        comparison["frame_identification"] = {k: round(v, 4) for k, v in ident.report(ident.fitted).items()}
    warnings = list(data.warnings) + noisy_channels(data) + S.warnings + (D.warnings if D else [])
    return Diagnosis(
        cause=S.cause, location=top.location if top else None, frequency_hz=top.frequency_hz if top else None,
        parameters=top.report(top.fitted) if top else {}, evidence=_evidence(S, comparison), ranked=S.ranked,
        gain=S.gain(), effects=S.effects() + (D.effects() if D else []), comparison=comparison, ctx=ctx,
        evaluator=ev_all, winner=top if top else (D.top if D else None), extended_pred=ev_all.final,
        n_fit=sp.last_held_start(), seconds=time.perf_counter() - t0, warnings=warnings, findings=S.findings(),
        damper=_damper_json(D, comparison) if D else None, judging=judging, unexplained=S.unexplained,
        all_winners=S.winners + (D.winners if D else []))


def _check_judgeable(ctx: Context) -> None:
    """Records the project cannot judge: too short for the frame's first mode, or no ground excitation."""
    n = len(ctx.ground)
    f1 = min(m.frequency_hz for m in compare.structure_modes(ctx.system.structure))
    need = max(MIN_SAMPLES, int(MIN_PERIODS / f1 / ctx.dt_s))
    if n < need:
        raise DataError(f"{ctx.data.source or 'data'}: {n} samples ({n * ctx.dt_s:.3g} s) are too short to judge "
                        f"a frame whose first mode is {f1:.3g} Hz; give at least {need * ctx.dt_s:.3g} s")
    _check_not_in_g(ctx.data)
    floor_sd = max(float(np.std(ctx.data.accel_mps2[:, j])) for j in range(ctx.data.n_floors))
    if float(np.std(ctx.ground)) <= 0 or floor_sd <= 0:
        raise DataError(f"{ctx.data.source or 'data'}: ground_accel_mps2 or every floor acceleration is constant: "
                        "the record has no excitation to judge a model on; give a run with ground motion")


def _check_not_in_g(data: MeasuredData) -> None:
    """An acceleration column in g (or a floor's alone) would be judged as a huge sensor gain: refuse it."""
    src = data.source or "data"
    cols = {"ground_accel_mps2": data.ground_accel_mps2,
            **{f"accel_{j + 1}_mps2": data.accel_mps2[:, j] for j in range(data.n_floors)}}
    peaks = {c: float(np.max(np.abs(x))) for c, x in cols.items()}
    if 0 < max(peaks.values()) < G_PEAK_MPS2:
        raise DataError(f"{src}: every acceleration column peaks below {G_PEAK_MPS2} m/s^2 (max "
                        f"{max(peaks.values()):.3g}): the columns look like g; multiply them by 9.80665")
    floors = [c for c in cols if c != "ground_accel_mps2"]
    for c in floors:
        ref = float(np.median([peaks[o] for o in floors if o != c])) if len(floors) > 1 else 0.0
        if ref > 0 and 0 < peaks[c] < ref / G_RATIO:
            raise DataError(f"{src}: column {c} peaks at {peaks[c]:.3g} m/s^2, 1/{ref / peaks[c]:.1f} of the other "
                            "floors: it looks like g; multiply it by 9.80665 (or fix the channel's scale)")


def judge(ctx: Context, sp: Split, channels: list[str], stage: str, nominal: Variant | None = None) -> Judgment:
    """Fit the stage's library on the fitting blocks, judge on the others; up to two effects, ranked."""
    ev = Evaluator(ctx, sp, channels, nominal)
    held = sp.held
    none_cost = ev.cost(ev.base_full, held)
    none_nrmse = compare.mean_nrmse(ev.meas, ev.base_full, held)
    winners: list[Candidate] = []
    ranked: list[dict[str, Any]]
    cur_ev, cur_cost, cur_nrmse, ranked = ev, none_cost, none_nrmse, []
    for step in range(2):
        taken = {(w.cause, w.location) for w in winners}
        cands = [c for c in library(cur_ev, stage) if (c.cause, c.location) not in taken]
        _fit_all(cur_ev, cands)
        best = _best_per_cause(cands)
        if step == 0:
            ranked = [{"cause": "none", "location": None, "score": round(none_cost, 4)}]
            ranked += [{"cause": c.cause, "location": c.location, "score": round(_score(c), 4)} for c in best]
            ranked.sort(key=lambda r: r["score"])
        w = _decide(best, cur_cost, cur_nrmse, second=step > 0)
        if w is None:
            break
        if w.holdout_cost > 1.0 + TOL_EXPLAINED and not w.sensor_only and step == 0:
            _polish(cur_ev, w)  # what a short fit leaves must not be taken for a second effect
        winners.append(w)
        cur_cost, cur_nrmse = w.holdout_cost, w.holdout_nrmse
        if cur_cost <= 1.0 + TOL_EXPLAINED or step == 1:
            break
        cur_ev = Evaluator(ctx, sp, channels, nominal=w.build(w.x), sigma=ev.sigma)
    if winners:
        last = winners[-1]
        variant = last.build(last.x)
        pred = cur_ev.run(variant, last.sensor_only)  # cur_ev's base holds the first effect, if any
    else:
        variant, pred = ev.nominal, ev.base_full
    j = Judgment("none", winners, ev, ranked, none_cost, none_nrmse, cur_cost, cur_nrmse, pred, variant)
    j.cause = winners[0].cause if winners else "none"
    if cur_cost > 1.0 + TOL_EXPLAINED:
        j.unexplained = unexplained_evidence(ev, pred, sp)
        if not winners:
            j.cause = "unexplained"
        else:
            j.warnings.append(f"{stage}: a misfit above the noise remains after {', '.join(w.cause for w in winners)}"
                              f" (J={cur_cost:.3g}, noise only = 1): {j.unexplained['summary']}")
    j.warnings += _bound_warnings(winners) + _zero_baseline_warnings(ev, held)
    return j


def _fit_all(ev: Evaluator, cands: list[Candidate]) -> None:
    for cand in cands:
        t = time.perf_counter()
        screen(ev, cand)
        cand.seconds = time.perf_counter() - t
    model_cands = sorted((c for c in cands if not c.sensor_only), key=lambda c: c.fit_cost)
    # a damper law's many parameters rarely screen well in one step: it always gets the full fit
    rest = model_cands[N_REFINE:]
    # so does the best-screened mode (three coupled parameters from a spectral seed)
    modes = [c for c in rest if c.cause == "unmodeled_mode"][:1]
    model_cands = model_cands[:N_REFINE] + modes + [c for c in rest if c.cause == "damper_model"]
    for cand in model_cands:
        t = time.perf_counter()
        refine(ev, cand)
        cand.seconds += time.perf_counter() - t
    for cand in cands:
        pred = ev.run(cand.build(cand.x), cand.sensor_only)
        cand.holdout_cost = ev.cost(pred, ev.held)
        cand.holdout_nrmse = compare.mean_nrmse(ev.meas, pred, ev.held)


#: evaluations of the winner's longer fit before a second effect is looked for
POLISH_NFEV = 120


def _polish(ev: Evaluator, w: Candidate) -> None:
    """A longer least-squares fit of the winner; kept only if it also judges better."""
    before = (w.fitted.copy(), w.fit_cost, w.holdout_cost, w.holdout_nrmse)
    w.fit_cost = np.inf
    refine(ev, w, max_nfev=POLISH_NFEV)
    pred = ev.run(w.build(w.x), w.sensor_only)
    cost, nrmse = ev.cost(pred, ev.held), compare.mean_nrmse(ev.meas, pred, ev.held)
    if cost < before[2]:
        w.holdout_cost, w.holdout_nrmse = cost, nrmse
    else:
        w.x, w.fit_cost, w.holdout_cost, w.holdout_nrmse = before


def _merged(ctx: Context, S: Judgment, D: Judgment | None) -> SimpleNamespace:
    """Every channel's measurement, nominal prediction, noise floor and final prediction in one view."""
    evs = [S] + ([D] if D else [])
    return SimpleNamespace(ctx=ctx, meas={k: v for j in evs for k, v in j.ev.meas.items()},
                           base_full={k: v for j in evs for k, v in j.ev.base_full.items()},
                           sigma={k: v for j in evs for k, v in j.ev.sigma.items()},
                           final={k: v for j in evs for k, v in j.final_pred.items()})


#: a channel whose white-noise floor exceeds the median of its kind by this factor gets a warning
NOISE_RATIO_WARN = 3.0


def noisy_channels(data: MeasuredData) -> list[str]:
    """sensor_noise is a data-quality finding, not a model extension (no model predicts noise, so it
    cannot show an NRMSE gain): compare each accelerometer's noise floor with the others'."""
    sig = {f"accel_{j + 1}_mps2": compare.noise_sigma(data.accel_mps2[:, j]) for j in range(data.n_floors)}
    out = []
    for c, s in sig.items():
        ref = float(np.median([v for k, v in sig.items() if k != c]))
        if ref > 0 and s > NOISE_RATIO_WARN * ref:
            out.append(f"sensor_noise: column {c} has a white-noise floor of {s:.3g} m/s^2, {s / ref:.1f}x the other "
                       "accelerometers'; check its cable, mounting and range setting")
    return out


def _score(c: Candidate) -> float:
    return c.holdout_cost + PENALTY_PER_PARAM * c.n_params


def _best_per_cause(cands: list[Candidate]) -> list[Candidate]:
    """The best-scoring location of each cause, best cause first."""
    best: dict[str, Candidate] = {}
    for c in cands:
        if c.cause not in best or _score(c) < _score(best[c.cause]):
            best[c.cause] = c
    return sorted(best.values(), key=_score)


def _decide(best: list[Candidate], none_cost: float, none_nrmse: float, second: bool = False) -> Candidate | None:
    if not best:
        return None
    top = best[0]
    # Noise in the measured inputs drives the model too and leaves a colored residual that extensions can
    # partly fit; the bar rises with the excess over the noise (and more for a second effect).
    frac = SECOND_EXCESS_FRACTION if second else EXCESS_FRACTION
    bar = max(MIN_IMPROVEMENT, frac * (none_cost - 1.0))
    if none_cost - _score(top) < bar or top.holdout_nrmse >= none_nrmse:
        return None
    return top


def unexplained_evidence(ev: Evaluator, pred: dict[str, np.ndarray], sp: Split) -> dict:
    """Which channels miss beyond the noise, in which band, and how far the residual is from white."""
    fs = 1.0 / ev.ctx.dt_s
    costs = ev.channel_costs(pred, sp.held)
    bad = [c for c, v in sorted(costs.items(), key=lambda kv: -kv[1]) if v > 1.0 + TOL_EXPLAINED]
    worst = bad[0] if bad else max(costs, key=lambda c: costs[c])
    r = (ev.meas[worst] - pred[worst]) / ev.sigma[worst]
    f, p = compare.welch(r, fs, nperseg_s=min(4.0, 0.25 * len(r) / fs))
    excess = np.clip(p * fs / 2.0 - 1.0, 0.0, None)   # whitened PSD over the white-noise level
    band = _band_of(f, excess)
    rt = compare.residual_test(worst, r, {}, fs)
    summary = (f"channels {', '.join(f'{c} (J={costs[c]:.3g})' for c in bad[:4]) or worst}; residual power above "
               f"the noise in {band[0]:.3g}-{band[1]:.3g} Hz (peak {band[2]:.3g} Hz); residual autocorrelation "
               f"outside its 99 % bounds at {100 * rt.fraction_outside_auto:.0f} % of lags (white: ~1 %)")
    return {"channels": {c: round(costs[c], 4) for c in bad}, "band_hz": [round(band[0], 3), round(band[1], 3)],
            "peak_hz": round(band[2], 3), "autocorr_fraction_outside_99": round(rt.fraction_outside_auto, 3),
            "summary": summary}


def _band_of(f: np.ndarray, excess: np.ndarray) -> tuple[float, float, float]:
    """The frequency range holding the central 80 % of the excess power, and its peak."""
    if excess.sum() <= 0:
        return 0.0, float(f[-1]), 0.0
    c = np.cumsum(excess) / excess.sum()
    lo = float(f[int(np.searchsorted(c, 0.1))])
    hi = float(f[min(int(np.searchsorted(c, 0.9)), len(f) - 1)])
    return lo, hi, float(f[int(np.argmax(excess))])


def _bound_warnings(winners: list[Candidate]) -> list[str]:
    out = []
    for w in winners:
        span = w.hi - w.lo
        for name, x, lo, hi, sp in zip(w.names, w.fitted, w.lo, w.hi, span, strict=True):
            if x <= lo + 1e-3 * sp or x >= hi - 1e-3 * sp:
                side = "lower" if x <= lo + 1e-3 * sp else "upper"
                out.append(f"{w.cause} at {w.location}: parameter {name}={x:.4g} is at its {side} search bound "
                           f"[{lo:.4g}, {hi:.4g}]; the true value may lie beyond it")
    return out


def _zero_baseline_warnings(ev: Evaluator, held: np.ndarray) -> list[str]:
    bad = [c for c in ev.channels if compare.nrmse(ev.meas[c][held], ev.base_full[c][held]) >= 1.0]
    if not bad:
        return []
    return [f"the nominal model predicts {', '.join(bad)} no better than predicting zero (held-out NRMSE >= 1): "
            "check the system config (units, masses, stiffness) before reading the verdict"]


def summarize(ev: Evaluator | SimpleNamespace, ext: dict[str, np.ndarray], sp: Split) -> dict:
    """Per-channel NRMSE, identified modes vs the model's, residual-test summary (for JSON and report)."""
    ctx = ev.ctx
    fs = 1.0 / ctx.dt_s
    fit, held = sp.fit, sp.held
    channels = {c: {"nrmse_fit_nominal": round(compare.nrmse(ev.meas[c][fit], ev.base_full[c][fit]), 5),
                    "nrmse_heldout_nominal": round(compare.nrmse(ev.meas[c][held], ev.base_full[c][held]), 5),
                    "nrmse_heldout_extended": round(compare.nrmse(ev.meas[c][held], ext[c][held]), 5),
                    "noise_sigma": float(f"{ev.sigma[c]:.4g}")} for c in ctx.channels}
    top = f"accel_{ctx.data.n_floors}_mps2"
    f, Hm, coh = compare.transfer(ctx.ground, ev.meas[top], fs)
    _, Hn, _ = compare.transfer(ctx.ground, ev.base_full[top], fs)
    inputs = {"ground_accel_mps2": ctx.ground[held]}
    for j, d in enumerate(ctx.system.damper_names):
        if ctx.force is not None:  # ctx.forced (force is None otherwise)
            inputs[f"damper_{d}_force_N"] = ctx.force[held, j]
        if ctx.has_cmd:
            inputs[f"damper_{d}_cmd_V"] = ctx.cmd_sent[held, j]
    tests = {c: compare.residual_test(c, ev.meas[c][held] - ev.base_full[c][held], inputs, fs)
             for c in ctx.channels}
    return {
        "channels": channels,
        "modes_measured": _modes(compare.pick_modes(f, Hm)),
        "modes_nominal_sim": _modes(compare.pick_modes(f, Hn)),
        "modes_note": "measured / nominal_sim: peaks of the ground -> top-floor H1 (frequency reliable, half-power "
                      "damping limited by the record length); *_model: eigenvalues of the frame without dampers",
        "coherence_mean_0_10hz": round(float(np.mean(coh[(f > 0.3) & (f < 10)])), 3),
        "residual_tests": {c: {"autocorr_fraction_outside_99": round(t.fraction_outside_auto, 3),
                               "max_crosscorr": {k: [round(v[0], 3), round(v[1], 3)] for k, v in t.max_cross.items()},
                               "bound_99": round(t.bound, 4)} for c, t in tests.items()},
        "split": sp.describe(ctx.dt_s, ctx.ground),
    }


def _modes(modes: list[compare.Mode]) -> list[list[float]]:
    return [[round(m.frequency_hz, 3), round(m.damping_ratio, 4)] for m in modes]


def _evidence(J: Judgment, comparison: dict) -> str:
    chans = {c: v for c, v in comparison["channels"].items() if c in J.ev.channels}
    worst = max(chans.items(), key=lambda kv: kv[1]["nrmse_heldout_nominal"])
    sp = comparison["split"]
    head = (f"held-out whitened residual of the nominal model J={J.none_cost:.3g} (noise only = 1) on "
            f"{sp['scheme']} ({sp['n_blocks']} blocks of {sp['block_s']:.3g} s, held-out share of the ground "
            f"motion energy {sp['heldout_ground_energy_share']:.2f}); worst channel {worst[0]} NRMSE "
            f"{worst[1]['nrmse_heldout_nominal']:.3g}; {comparison['mode']}")
    if not J.winners:
        if J.cause == "unexplained" and J.unexplained is not None:
            return f"{head}; no extension in the library explains the misfit: {J.unexplained['summary']}"
        return f"{head}; the nominal model explains the judged blocks down to the noise floor"
    parts = []
    for w in J.winners:
        params = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                           for k, v in w.report(w.fitted).items())
        parts.append(f"{w.cause} at {w.location} ({params}) lowers J to {w.holdout_cost:.3g}")
    return f"{head}; " + "; then ".join(parts) + " on the held-out blocks"


def _damper_json(D: Judgment, comparison: dict) -> dict:
    top = D.top
    return {"cause": D.cause, "location": top.location if top else None,
            "parameters": top.report(top.fitted) if top else {}, "gain": D.gain(), "findings": D.findings(),
            "ranked": D.ranked, "unexplained": D.unexplained, "evidence": _evidence(D, comparison)}
