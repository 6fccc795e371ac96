"""Bare frames (no dampers, accelerations only, ~120 Hz): a light lab frame diagnosed against a model.

Data from the independent generator (tests/foreign/diag_data.py): a small 3-story frame, table + 3 floor
accelerometers at 120 Hz. The softer variant (modes 3.7/11.6/18.5 Hz) judged against the stiffer one's model
(8/25/40 Hz) must come out as a stiffness change of all stories with a held-out gain of at least 50 %; the
stiffer variant against its own model must come out clean.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import pytest  # noqa: E402
from diag_data import Case, Frame, simulate, small_frame  # noqa: E402

from analysis.diagnose import diagnose  # noqa: E402
from analysis.measured_data import validate_columns  # noqa: E402
from sim_plant.plant import System  # noqa: E402
from sim_plant.structure import ShearBuilding  # noqa: E402

RATE_HZ = 120.0


def bare_system(frame: Frame) -> System:
    """The model a lab would write down for the frame: masses, story stiffness, 2 % Rayleigh damping."""
    s = ShearBuilding(tuple(frame.masses_kg), tuple(frame.k_N_per_m), frame.zeta, (1, 3), 0.3, "small frame")
    return System("small_frame", s, (), 1.0 / RATE_HZ, "foh", 0, "")


def _data(softer: bool, seed: int):
    case = Case("small frame" + (" (softer)" if softer else ""), frame=small_frame(softer), damper=None,
                command="none", rate_hz=RATE_HZ, seconds=20.0, envelope="throughout", pga_mps2=2.0, seed=seed,
                columns="accel", band_hz=45.0)
    return validate_columns(simulate(case), 3, [], case.name)


@pytest.fixture(scope="module")
def stiff_model() -> System:
    return bare_system(small_frame(False))


def test_softer_frame_against_the_stiffer_model_is_a_stiffness_change_of_all_stories(stiff_model):
    d = diagnose(stiff_model, _data(True, 11), identify=False)
    print(d.to_json()["evidence"], d.parameters, d.gain)
    assert d.cause == "stiffness_change" and d.location == "all stories"
    assert d.parameters["factor"] == pytest.approx(0.214, rel=0.05)
    assert d.gain["improvement"] >= 0.5
    assert d.judging == "structure without dampers" and d.damper is None
    if d.gain["before"] >= 1.0:
        assert any("no better than predicting zero" in w for w in d.warnings)


def test_stiffer_frame_against_its_own_model_is_clean(stiff_model):
    d = diagnose(stiff_model, _data(False, 12), identify=False)
    assert d.cause == "none", d.evidence
    assert d.gain["whitened_before"] <= 1.3
