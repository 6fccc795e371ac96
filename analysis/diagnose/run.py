"""The whole diagnosis: compare, fit every candidate extension, name the cause, measure the gain.

Data are split in time: the first ``fit_fraction`` fits each candidate's parameters, the rest judges
them. The judging statistic is the whitened held-out residual J (mean over channels of the mean
square residual over that channel's noise level; J = 1 when the model explains everything but the
noise). A candidate wins when it has the lowest J + ``PENALTY_PER_PARAM`` x (number of parameters)
and lowers J by at least ``MIN_IMPROVEMENT`` (a tenth of the noise variance per channel) or
``EXCESS_FRACTION`` of J - 1, whichever is larger, and also
lowers the held-out NRMSE; otherwise the diagnosis is ``none``. So an extension that only fits
noise (its held-out gain is ~ k/N) loses to ``none``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from analysis.diagnose import compare
from analysis.diagnose.candidates import Candidate, Evaluator, frame_identification, library, refine, screen
from analysis.diagnose.model import Context
from analysis.measured_data import MeasuredData
from sim_plant.plant import System

FIT_FRACTION = 0.6
MIN_IMPROVEMENT = 0.1
PENALTY_PER_PARAM = 0.005
#: ... or this fraction of the nominal model's excess over the noise (J_none - 1), whichever is larger
EXCESS_FRACTION = 0.1
#: model (non-sensor) candidates that get the full least-squares fit after screening
N_REFINE = 4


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
    evaluator: Evaluator
    winner: Candidate | None
    extended_pred: dict[str, np.ndarray]
    n_fit: int
    seconds: float
    warnings: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        return {"cause": self.cause, "location": self.location, "frequency_hz": self.frequency_hz,
                "parameters": self.parameters, "evidence": self.evidence, "ranked": self.ranked, "gain": self.gain,
                "extension_effects": self.effects, "comparison": self.comparison, "warnings": self.warnings,
                "seconds": round(self.seconds, 2)}


def diagnose(system: System, data: MeasuredData, force_hold: str = "zoh",
             fit_fraction: float = FIT_FRACTION, identify: bool = True) -> Diagnosis:
    """Diagnose data against system; identify=False skips the frame identification (report only)."""
    t0 = time.perf_counter()
    ctx = Context(system, data, force_hold)
    n = data.n_samples
    n_fit = int(fit_fraction * n)
    ev = Evaluator(ctx, n_fit)
    held = slice(n_fit, n)
    none_cost = ev.cost(ev.base_full, held)
    none_nrmse = compare.mean_nrmse(ev.meas, ev.base_full, held)
    cands = library(ev)
    for cand in cands:
        t = time.perf_counter()
        screen(ev, cand)
        cand.seconds = time.perf_counter() - t
    model_cands = sorted((c for c in cands if not c.sensor_only), key=lambda c: c.fit_cost)
    for cand in model_cands[:N_REFINE]:
        t = time.perf_counter()
        refine(ev, cand)
        cand.seconds += time.perf_counter() - t
    for cand in cands:
        pred = ev.run(cand.build(cand.x), cand.sensor_only, None)
        cand.holdout_cost = ev.cost(pred, held)
        cand.holdout_nrmse = compare.mean_nrmse(ev.meas, pred, held)
    best = _best_per_cause(cands)
    ranked = [{"cause": "none", "location": None, "score": round(none_cost, 4)}]
    ranked += [{"cause": c.cause, "location": c.location, "score": round(_score(c), 4)} for c in best]
    ranked.sort(key=lambda r: r["score"])
    winner = _decide(best, none_cost, none_nrmse)
    ext_pred = ev.run(winner.build(winner.x), winner.sensor_only, None) if winner else ev.base_full
    after = winner.holdout_nrmse if winner else none_nrmse
    gain = {"metric": "nrmse", "before": round(none_nrmse, 5), "after": round(after, 5),
            "improvement": round(1.0 - after / none_nrmse, 4) if none_nrmse > 0 else 0.0,
            "whitened_before": round(none_cost, 4), "whitened_after": round(winner.holdout_cost if winner
                                                                            else none_cost, 4)}
    comparison = summarize(ev, ext_pred, n_fit)
    ext_structure = winner.build(winner.x).structure if winner else ctx.system.structure
    comparison["modes_nominal_model"] = _modes(compare.structure_modes(ctx.system.structure))
    comparison["modes_extended_model"] = _modes(compare.structure_modes(ext_structure))
    if identify:
        ident = refine(ev, screen(ev, frame_identification(ev.nominal)))
        comparison["modes_identified"] = _modes(compare.structure_modes(ident.build(ident.x).structure))
        comparison["frame_identification"] = {k: round(v, 4) for k, v in ident.report(ident.x).items()}
    return Diagnosis(
        cause=winner.cause if winner else "none", location=winner.location if winner else None,
        frequency_hz=winner.frequency_hz if winner else None,
        parameters=winner.report(winner.x) if winner else {},
        evidence=_evidence(winner, best, none_cost, ev, comparison), ranked=ranked, gain=gain,
        effects=winner.effects(winner.x) if winner else [], comparison=comparison, ctx=ctx, evaluator=ev,
        winner=winner, extended_pred=ext_pred, n_fit=n_fit, seconds=time.perf_counter() - t0,
        warnings=list(data.warnings) + noisy_channels(data))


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


def _decide(best: list[Candidate], none_cost: float, none_nrmse: float) -> Candidate | None:
    if not best:
        return None
    top = best[0]
    # Noise in the measured inputs (ground, forces) drives the model too and leaves a colored residual
    # (J_none > 1 on clean data) that extensions can partly fit; the bar rises with that excess.
    bar = max(MIN_IMPROVEMENT, EXCESS_FRACTION * (none_cost - 1.0))
    if none_cost - _score(top) < bar or top.holdout_nrmse >= none_nrmse:
        return None
    return top


def summarize(ev: Evaluator, ext: dict[str, np.ndarray], n_fit: int) -> dict:
    """Per-channel NRMSE, identified modes vs the model's, residual-test summary (for JSON and report)."""
    ctx = ev.ctx
    fs = 1.0 / ctx.dt_s
    held = slice(n_fit, len(ctx.ground))
    channels = {c: {"nrmse_fit_nominal": round(compare.nrmse(ev.meas[c][:n_fit], ev.base_full[c][:n_fit]), 5),
                    "nrmse_heldout_nominal": round(compare.nrmse(ev.meas[c][held], ev.base_full[c][held]), 5),
                    "nrmse_heldout_extended": round(compare.nrmse(ev.meas[c][held], ext[c][held]), 5),
                    "noise_sigma": float(f"{ev.sigma[c]:.4g}")} for c in ctx.channels}
    top = f"accel_{ctx.data.n_floors}_mps2"
    f, Hm, coh = compare.transfer(ctx.ground, ev.meas[top], fs)
    _, Hn, _ = compare.transfer(ctx.ground, ev.base_full[top], fs)
    modes_meas = compare.pick_modes(f, Hm)
    modes_nom = compare.pick_modes(f, Hn)
    inputs = {"ground_accel_mps2": ctx.ground[held]}
    for j, d in enumerate(ctx.system.damper_names):
        if ctx.forced:
            inputs[f"damper_{d}_force_N"] = ctx.force[held, j]
        if ctx.has_cmd:
            inputs[f"damper_{d}_cmd_V"] = ctx.cmd_sent[held, j]
    tests = {c: compare.residual_test(c, ev.meas[c][held] - ev.base_full[c][held], inputs, fs)
             for c in ctx.channels}
    return {
        "channels": channels,
        "modes_measured": _modes(modes_meas),
        "modes_nominal_sim": _modes(modes_nom),
        "modes_note": "measured / nominal_sim: peaks of the ground -> top-floor H1 (frequency reliable, half-power "
                      "damping limited by the record length); *_model: eigenvalues of the frame without dampers",
        "coherence_mean_0_10hz": round(float(np.mean(coh[(f > 0.3) & (f < 10)])), 3),
        "residual_tests": {c: {"autocorr_fraction_outside_99": round(t.fraction_outside_auto, 3),
                               "max_crosscorr": {k: [round(v[0], 3), round(v[1], 3)] for k, v in t.max_cross.items()},
                               "bound_99": round(t.bound, 4)} for c, t in tests.items()},
        "split": {"fit_s": round(n_fit * ctx.dt_s, 3), "heldout_s": round((len(ctx.ground) - n_fit) * ctx.dt_s, 3)},
        "mode": "structure driven by measured damper forces" if ctx.forced else
                ("structure and damper model driven by measured commands" if ctx.system.n_dampers
                 else "structure without dampers"),
    }


def _modes(modes: list[compare.Mode]) -> list[list[float]]:
    return [[round(m.frequency_hz, 3), round(m.damping_ratio, 4)] for m in modes]


def _evidence(winner: Candidate | None, best: list[Candidate], none_cost: float, ev: Evaluator,
              comparison: dict) -> str:
    worst = max(comparison["channels"].items(), key=lambda kv: kv[1]["nrmse_heldout_nominal"])
    head = (f"held-out whitened residual of the nominal model J={none_cost:.3g} (noise only = 1); worst channel "
            f"{worst[0]} NRMSE {worst[1]['nrmse_heldout_nominal']:.3g}; {comparison['mode']}")
    runner = [c for c in best if c is not winner][:1]
    nxt = (f"; next: {runner[0].cause} at {runner[0].location} J={runner[0].holdout_cost:.3g}" if runner else "")
    if winner is None:
        top = f"best extension {best[0].cause} ({best[0].location}) J={best[0].holdout_cost:.3g}" if best else ""
        return (f"{head}; no extension lowers J enough ({top}): the model explains the data as well as any "
                "extension in the library")
    params = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                       for k, v in winner.report(winner.x).items())
    return (f"{head}; {winner.cause} at {winner.location} ({params}) lowers J to {winner.holdout_cost:.3g} on "
            f"the held-out part{nxt}")
