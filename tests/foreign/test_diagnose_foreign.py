"""The diagnosis on data it did not make: an independent simulator (tests/foreign/diag_data.py) hides one effect
(or two, or none) per case; the diagnosis must name it.

The nominal model the data are judged against is the NCREE frame with a static viscous + tanh-friction damper
whose coefficients the generator's ``viscous_tanh`` law shares (a lab that wrote its damper law down); the
generator's other laws (Bingham, Dahl) are foreign to it. Rates 200 Hz-2 kHz, strong motion early, late and
throughout, records of 3-8 s, commands piecewise-constant or bang-bang, force columns present or left out.
Required: >= 90 % named right, no cause on clean data, a positive held-out gain whenever a cause is named;
the table and the share are printed (pytest -s).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from dataclasses import replace  # noqa: E402

import pytest  # noqa: E402
from diag_data import NOMINAL_DAMPER, Case, Frame, ncree_frame, simulate  # noqa: E402

from analysis.diagnose import diagnose  # noqa: E402
from analysis.diagnose.static_damper import ViscousCoulombDamper  # noqa: E402
from analysis.measured_data import validate_columns  # noqa: E402
from sim_plant.plant import DamperSlot, System, load_system  # noqa: E402

#: 46 diagnoses of 3-6 s records: minutes on a loaded machine, beyond the default per-test timeout
pytestmark = [pytest.mark.slow, pytest.mark.timeout(2400)]

RATES = (200.0, 500.0, 1000.0, 2000.0)
ENVELOPES = ("early", "late", "throughout")
STRUCTURE_CAUSES = ("stiffness_change", "damping_change", "mass_change", "unmodeled_mode", "softening_stiffness",
                    "sensor_gain", "sensor_bias", "sensor_delay")
DAMPER_CAUSES = ("actuator_lag", "actuator_delay", "damper_model")


def _frame(**changes: object) -> Frame:
    return replace(ncree_frame(), **changes)


def _k(*factors: float) -> tuple[float, ...]:
    return tuple(k * f for k, f in zip(ncree_frame().k_N_per_m, factors, strict=True))


def _m(floor: int, factor: float) -> tuple[float, ...]:
    m = list(ncree_frame().masses_kg)
    m[floor - 1] *= factor
    return tuple(m)


def _cases() -> list[tuple[Case, list[tuple[str, str | None]]]]:
    """(case, expected findings as (cause, location); location None = any)."""
    out: list[tuple[Case, list[tuple[str, str | None]]]] = []

    def add(name: str, expect: list[tuple[str, str | None]], **kw: object) -> None:
        i = len(out)
        kw.setdefault("rate_hz", RATES[i % 4])
        kw.setdefault("envelope", ENVELOPES[i % 3])
        kw.setdefault("columns", "all" if i % 3 != 2 else "no_force")
        kw.setdefault("command", "bang_bang" if i % 5 == 4 else "piecewise")
        kw.setdefault("seconds", (3.0, 4.0, 6.0, 3.5, 5.0)[i % 5])
        out.append((Case(name, seed=1000 + i, **kw), expect))

    for s, f in ((1, 0.85), (2, 0.88), (3, 1.15), (2, 0.8)):
        add(f"k{s}x{f}", [("stiffness_change", f"story {s}")], frame=_frame(k_N_per_m=_k(*(
            f if j == s else 1.0 for j in (1, 2, 3)))))
    for f in (0.9, 1.12, 0.8):
        add(f"k_all x{f}", [("stiffness_change", "all stories")], frame=_frame(k_N_per_m=_k(f, f, f)))
    for s, d0 in ((1, 0.02), (2, 0.02), (1, 0.015)):
        d = tuple(d0 if j == s else 10.0 for j in (1, 2, 3))
        add(f"soft{s} d0={d0}", [("softening_stiffness", None)], frame=_frame(softening_d0_m=d), columns="all",
            envelope="throughout")
    for f in (1.6, 2.0, 0.6):
        add(f"zeta x{f}", [("damping_change", None)], frame=_frame(zeta=0.0525 * f))
    for fl, f in ((3, 1.15), (1, 1.2), (2, 0.85)):
        add(f"m{fl}x{f}", [("mass_change", f"floor {fl}")], frame=_frame(masses_kg=_m(fl, f)))
    # A light appendage well above the frame's modes moves with its floor: a mass change of about its own mass
    # fits such data as well as the mode does, so the data cannot tell them apart; these are heavier.
    for fl, hz, r in ((3, 7.5, 0.10), (2, 12.0, 0.10), (3, 2.2, 0.03)):
        add(f"appendage fl{fl} {hz}Hz", [("unmodeled_mode", f"floor {fl}")],
            frame=_frame(appendage=(fl, r * ncree_frame().masses_kg[fl - 1], hz, 0.01)))
    for col, g in (("accel_2_mps2", 0.88), ("accel_1_mps2", 1.1), ("accel_3_mps2", 0.93)):
        add(f"gain {col} {g}", [("sensor_gain", col)], sensor=("gain", col, g))
    for col, b in (("accel_3_mps2", 0.05), ("accel_1_mps2", -0.04), ("accel_2_mps2", 0.03)):
        add(f"bias {col} {b}", [("sensor_bias", col)], sensor=("bias", col, b))
    for col, dly in (("accel_1_mps2", 0.010), ("accel_3_mps2", 0.006), ("accel_2_mps2", 0.015)):
        add(f"delay {col} {dly * 1e3:.0f}ms", [("sensor_delay", col)], sensor=("delay", col, dly))
    for tau, cols in ((0.03, "all"), (0.05, "no_force"), (0.02, "all")):
        add(f"actuator lag {tau * 1e3:.0f}ms", [("actuator_lag", None)], actuator_lag_s=tau, columns=cols)
    for dly, cols in ((0.015, "all"), (0.03, "no_force"), (0.02, "all")):
        add(f"actuator delay {dly * 1e3:.0f}ms", [("actuator_delay", None)], actuator_delay_s=dly, columns=cols)
    for law, cols in (("bingham", "all"), ("dahl", "all"), ("bingham", "no_force"), ("dahl", "no_force")):
        add(f"{law} law, {cols}", [("damper_model", None)], damper=law, columns=cols)
    add("k2x0.85 + gain accel_1 0.9", [("stiffness_change", "story 2"), ("sensor_gain", "accel_1_mps2")],
        frame=_frame(k_N_per_m=_k(1.0, 0.85, 1.0)), sensor=("gain", "accel_1_mps2", 0.9), columns="all")
    add("zeta x1.8 + bias accel_2", [("damping_change", None), ("sensor_bias", "accel_2_mps2")],
        frame=_frame(zeta=0.0525 * 1.8), sensor=("bias", "accel_2_mps2", 0.05), columns="all")
    add("m3x1.15 + actuator lag 30ms", [("mass_change", "floor 3"), ("actuator_lag", None)],
        frame=_frame(masses_kg=_m(3, 1.15)), actuator_lag_s=0.03, columns="all")
    for i, (rate, env, cols, cmd) in enumerate(((200.0, "early", "all", "piecewise"),
                                                (500.0, "late", "no_force", "bang_bang"),
                                                (1000.0, "throughout", "all", "bang_bang"),
                                                (2000.0, "early", "no_force", "piecewise"),
                                                (500.0, "throughout", "accel", "piecewise"))):
        add(f"clean {i}", [], rate_hz=rate, envelope=env, columns=cols, command=cmd,
            seconds=(3.0, 5.0, 4.0, 3.0, 6.0)[i], damper=None if cols == "accel" else "viscous_tanh")
    return out


def nominal_system(dt_s: float) -> System:
    """The NCREE frame with the damper law the lab wrote down (the generator's viscous_tanh coefficients)."""
    p = NOMINAL_DAMPER
    model = ViscousCoulombDamper(p["c0"], p["c1"], p["f0"], p["f1"], 0.0, p["v0"], name="viscous+tanh (lab's law)")
    return load_system("miso").replace(dampers=(DamperSlot("A", 1, model, "viscous+tanh law"),),
                                       command_delay_ticks=0, dt_s=dt_s, name="ncree_viscous_tanh")


def _found(d) -> list[tuple[str, str | None]]:
    """Every named effect: the structure's findings, then the damper's (when judged apart)."""
    found = [(f["cause"], f["location"]) for f in d.findings]
    if d.damper:
        found += [(f["cause"], f["location"]) for f in d.damper["findings"]]
    return found


def _right(expect: list[tuple[str, str | None]], found: list[tuple[str, str | None]]) -> bool:
    if len(found) != len(expect):
        return False
    return all(any(c == fc and (loc is None or loc == fl) for fc, fl in found) for c, loc in expect)


def _run(case: Case, expect: list[tuple[str, str | None]]) -> dict:
    cols = simulate(case)
    data = validate_columns(cols, 3, [], case.name)
    system = nominal_system(1.0 / case.rate_hz)
    if case.columns == "accel":
        system = system.replace(dampers=())
    d = diagnose(system, data, force_hold="foh", identify=False)
    found = _found(d)
    gains = [d.gain["improvement"]] if d.findings else []
    if d.damper and d.damper["findings"]:
        gains.append(d.damper["gain"]["improvement"])
    return {"name": case.name, "expect": expect, "found": found, "cause": d.cause,
            "damper": d.damper["cause"] if d.damper else "-", "right": _right(expect, found), "gains": gains,
            "rate": case.rate_hz, "env": case.envelope, "cols": case.columns, "s": case.seconds,
            "why": d.evidence if not _right(expect, found) else ""}


@pytest.fixture(scope="module")
def results() -> list[dict]:
    out = [_run(c, e) for c, e in _cases()]
    print(f"\n{'case':30s} {'rate':>5s} {'env':10s} {'cols':8s} {'s':>4s} {'cause':20s} {'damper':15s} gain")
    for r in out:
        g = ",".join(f"{x:.2f}" for x in r["gains"]) or "-"
        print(f"{r['name']:30s} {r['rate']:5.0f} {r['env']:10s} {r['cols']:8s} {r['s']:4.1f} {r['cause']:20s} "
              f"{r['damper']:15s} {g:10s} {'ok' if r['right'] else 'MISS ' + str(r['found'])}")
        if r["why"]:
            print(f"    why: {r['why'][:300]}")
    hidden = [r for r in out if r["expect"]]
    hits = sum(r["right"] for r in hidden)
    print(f"named right: {hits}/{len(hidden)} = {hits / len(hidden):.1%}; clean cases with no cause: "
          f"{sum(r['right'] for r in out if not r['expect'])}/{sum(1 for r in out if not r['expect'])}")
    return out


def test_enough_cases_over_every_cause(results):
    named = {c for r in results for c, _ in r["expect"]}
    assert named >= set(STRUCTURE_CAUSES) | set(DAMPER_CAUSES)
    assert len([r for r in results if r["expect"]]) >= 40
    assert {r["rate"] for r in results} == set(RATES) and {r["env"] for r in results} == set(ENVELOPES)


def test_names_the_right_cause_in_at_least_90_percent(results):
    hidden = [r for r in results if r["expect"]]
    rate = sum(r["right"] for r in hidden) / len(hidden)
    assert rate >= 0.9, [(r["name"], r["found"]) for r in hidden if not r["right"]]


def test_no_cause_on_clean_data(results):
    clean = [r for r in results if not r["expect"]]
    assert clean and all(r["found"] == [] and r["cause"] == "none" for r in clean), [
        (r["name"], r["cause"], r["found"]) for r in clean]


def test_a_named_cause_always_shows_a_positive_heldout_gain(results):
    named = [r for r in results if r["found"]]
    assert named and all(g > 0 for r in named for g in r["gains"]), [(r["name"], r["gains"]) for r in named]
