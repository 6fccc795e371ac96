"""The diagnosis must find an effect hidden in data from the software plant (Bouc-Wen truth dampers).

Cases: one effect drawn at random per case (seeded), three per cause id over all of them, random
magnitudes within the ranges a lab meets, 1 % white noise on every channel, four ground motions,
both configurations, with and without the damper force (and displacement) columns; plus clean cases.
Required: the right cause in >= 90 % of the effect cases, no cause on clean data, and a positive
held-out gain whenever a cause is named. A table of every case is printed (pytest -s).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from analysis.diagnose import diagnose  # noqa: E402
from analysis.synthetic_measured import drop_columns, generate_measured  # noqa: E402
from sim_plant.effects import parse_effects  # noqa: E402
from sim_plant.ground_motion import GroundMotion, load_record  # noqa: E402
from sim_plant.plant import load_system  # noqa: E402

DURATION_S = 10.0
MOTIONS = ("el_centro", "kobe", "tcu076", "artificial")
CAUSES = ("stiffness_change", "damping_change", "mass_change", "unmodeled_mode", "sensor_gain", "sensor_bias",
          "sensor_delay", "actuator_delay", "actuator_lag", "damper_model", "input_scale")
CASES_PER_CAUSE = 3
N_CLEAN = 4
#: draw seed; QUAKELOOP_DIAG_SEED=... re-draws every case (the CI default is fixed so failures reproduce)
SEED = int(os.environ.get("QUAKELOOP_DIAG_SEED", "20061"))


def _either(rng: np.random.Generator, lo: float, hi: float) -> float:
    """A factor below or above 1 with |1 - factor| in [lo, hi]."""
    d = rng.uniform(lo, hi)
    return float(1 - d if rng.random() < 0.5 else 1 + d)


def draw_effect(cause: str, rng: np.random.Generator, dampers: tuple[str, ...]) -> str:
    col = f"accel_{rng.integers(1, 4)}_mps2"
    if cause == "stiffness_change":
        return f"stiffness_change:story={rng.integers(1, 4)},factor={_either(rng, 0.08, 0.2):.4f}"
    if cause == "damping_change":
        return f"damping_change:factor={rng.choice([rng.uniform(0.4, 0.7), rng.uniform(1.4, 2.0)]):.4f}"
    if cause == "mass_change":
        return f"mass_change:floor={rng.integers(1, 4)},factor={_either(rng, 0.05, 0.15):.4f}"
    if cause == "unmodeled_mode":
        return (f"unmodeled_mode:floor={rng.integers(1, 4)},hz={rng.uniform(8, 20):.3f},"
                f"mass_ratio={rng.uniform(0.02, 0.05):.4f},zeta={rng.uniform(0.01, 0.03):.4f}")
    if cause == "sensor_gain":
        return f"sensor_gain:column={col},factor={_either(rng, 0.05, 0.15):.4f}"
    if cause == "sensor_bias":
        return f"sensor_bias:column={col},value={rng.choice([-1, 1]) * rng.uniform(0.02, 0.06):.4f}"
    if cause == "sensor_delay":
        return f"sensor_delay:column={col},ms={rng.integers(3, 11)}"
    if cause == "actuator_delay":
        return f"actuator_delay:ms={rng.integers(10, 31)}"
    if cause == "actuator_lag":
        return f"actuator_lag:ms={rng.uniform(15, 40):.2f}"
    if cause == "damper_model":
        param = rng.choice(["alpha_a", "c0a", "alpha_b"])
        factor = rng.choice([rng.uniform(0.6, 0.75), rng.uniform(1.3, 1.6)])
        return f"damper_model:damper={rng.choice(dampers)},param={param},factor={factor:.4f}"
    if cause == "input_scale":
        return f"input_scale:factor={_either(rng, 0.05, 0.1):.4f}"
    raise ValueError(cause)


def _motion(name: str, seed: int) -> GroundMotion:
    m = load_record(name, 0.001, 100.0, seed=seed)
    a = m.accel_mps2
    start = max(0, int(np.argmax(np.abs(a) > 0.3 * np.max(np.abs(a)))) - 1000)
    seg = a[start:start + int(DURATION_S / 0.001)]
    return GroundMotion(m.name, 0.001, seg * (1.0 / np.max(np.abs(seg))), m.source)  # 100 gal in the window


def _cases() -> list[dict]:
    rng = np.random.default_rng(SEED)
    cases = []
    k = 0
    for cause in CAUSES:
        for i in range(CASES_PER_CAUSE):
            cases.append({"cause": cause, "config": "miso" if k % 2 == 0 else "mimo", "motion": MOTIONS[k % 4],
                          "columns": "all" if (k // 2) % 2 == 0 else "accel+cmd", "seed": SEED % 997 + k, "i": i})
            k += 1
    for i in range(N_CLEAN):
        cases.append({"cause": "none", "config": ("miso", "mimo")[i % 2], "motion": MOTIONS[(i + 1) % 4],
                      "columns": ("all", "all", "accel+cmd", "accel+cmd")[i], "seed": SEED % 997 + 500 + i, "i": i})
    for c in cases:
        dampers = ("A",) if c["config"] == "miso" else ("A", "B")
        c["spec"] = draw_effect(c["cause"], rng, dampers) if c["cause"] != "none" else None
    return cases


def _run(case: dict, systems: dict) -> dict:
    system = systems[case["config"]]
    effects = parse_effects([case["spec"]] if case["spec"] else [])
    data = generate_measured(system, _motion(case["motion"], case["seed"]), effects=effects, noise=0.01,
                             seed=case["seed"])
    if case["columns"] != "all":
        data = drop_columns(data, disp=True, force=True)
    d = diagnose(system, data, identify=False)  # the frame identification only feeds the report
    # With the forces measured the damper is judged apart: its verdict names actuator and damper causes.
    verdict = d.damper if d.cause == "none" and d.damper and d.damper["cause"] != "none" else d.to_json()
    best = next(r for r in verdict["ranked"] if r["cause"] != "none")
    return {**case, "found": verdict["cause"], "location": verdict["location"],
            "gain": verdict["gain"]["improvement"], "margin": verdict["gain"]["whitened_before"] - best["score"],
            "before": verdict["gain"]["before"], "after": verdict["gain"]["after"], "params": verdict["parameters"],
            "seconds": d.seconds, "structure": d.cause, "damper": d.damper["cause"] if d.damper else "-"}


@pytest.fixture(scope="module")
def results() -> list[dict]:
    systems = {"miso": load_system("miso"), "mimo": load_system("mimo")}
    out = [_run(c, systems) for c in _cases()]
    print(f"\n{'cause':16s} {'found':16s} {'cfg':4s} {'motion':10s} {'columns':9s} {'nrmse before->after':22s} "
          f"{'s':>5s} {'margin':>7s}  spec / fitted")
    for r in out:
        mark = "ok " if r["found"] == r["cause"] else "MISS"
        print(f"{r['cause']:16s} {r['found']:16s} {r['config']:4s} {r['motion']:10s} {r['columns']:9s} "
              f"{r['before']:.4f} -> {r['after']:.4f}     {r['seconds']:5.1f} {r['margin']:7.3f}  {mark} {r['spec']} / "
              f"{r['location']} {({k: round(v, 4) for k, v in r['params'].items() if isinstance(v, float)})}")
    return out


def test_enough_cases_over_every_cause_and_both_configs(results):
    causes = {r["cause"] for r in results if r["cause"] != "none"}
    assert causes == set(CAUSES)
    assert len([r for r in results if r["cause"] != "none"]) >= 30
    assert {r["config"] for r in results} == {"miso", "mimo"}
    assert {r["columns"] for r in results} == {"all", "accel+cmd"}


def test_names_the_right_cause_in_at_least_90_percent(results):
    hidden = [r for r in results if r["cause"] != "none"]
    hits = [r for r in hidden if r["found"] == r["cause"]]
    rate = len(hits) / len(hidden)
    print(f"\nhit rate {len(hits)}/{len(hidden)} = {rate:.1%}")
    assert rate >= 0.9, [(r["spec"], r["found"]) for r in hidden if r["found"] != r["cause"]]


def test_never_claims_a_cause_on_clean_data(results):
    clean = [r for r in results if r["cause"] == "none"]
    assert clean and all(r["structure"] == "none" and r["damper"] in ("none", "-") for r in clean), [
        (r["config"], r["structure"], r["damper"]) for r in clean]


def test_a_named_cause_always_shows_a_positive_gain(results):
    named = [r for r in results if r["found"] != "none"]
    assert named and all(r["gain"] > 0 and r["after"] < r["before"] for r in named)
