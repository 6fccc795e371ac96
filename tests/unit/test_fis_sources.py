"""FIS inputs that read observer states or forces, outputs that switch: the model, the JSON and its errors."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

import fis as fis_files
from core.errors import FISFileError
from fis.json_format import dumps_json, from_dict, loads_json, to_dict
from fis.matlab_fis import dumps_fis
from fis.model import FIS, MF, Rule, Variable, parse_source

CONTROLLERS = Path(__file__).resolve().parents[2] / "configs" / "controllers"


def sourced_fis(kind: str = "sugeno") -> FIS:
    """Two inputs on a drift velocity and a force, one switching output."""
    inputs = [Variable("drift_vel_1_mps", (-0.2, 0.2), [MF("neg", "trapmf", (-1, -0.9, -1e-4, 0)),
                                                         MF("pos", "trapmf", (0, 1e-4, 0.9, 1))], "drift_vel:1"),
              Variable("force_A_N", (-2e4, 2e4), [MF("neg", "trapmf", (-1e5, -9e4, -1, 0)),
                                                  MF("pos", "trapmf", (0, 1, 9e4, 1e5))], "force:A")]
    if kind == "sugeno":
        outputs = [Variable("cmd_A_V", (0.0, 1.2), [MF("off", "constant", (0.0,)), MF("on", "constant", (1.2,))],
                            switch_threshold_V=0.6)]
    else:
        outputs = [Variable("cmd_A_V", (0.0, 1.2), [MF("off", "gaussmf", (0.2, 0.0)), MF("on", "gaussmf", (0.2, 1.2))],
                            switch_threshold_V=0.6)]
    rules = [Rule((1, 1), (2,)), Rule((2, 2), (2,)), Rule((1, 2), (1,)), Rule((2, 1), (1,))]
    return FIS("sourced", kind, inputs, outputs, rules, defuzz_method="wtaver" if kind == "sugeno" else "centroid",
               observer={"ground_accel_std_mps2": 0.8, "sensor_noise_std_mps2": 0.03}).validate()


@pytest.mark.parametrize("kind", ["sugeno", "mamdani"])
def test_sources_switch_and_observer_round_trip(kind: str, tmp_path: Path) -> None:
    fis = sourced_fis(kind)
    doc = to_dict(fis)
    assert doc["inputs"][0]["source"] == "drift_vel:1" and doc["inputs"][1]["source"] == "force:A"
    assert doc["outputs"][0]["switch"] == {"threshold_V": 0.6}
    assert doc["observer"] == {"ground_accel_std_mps2": 0.8, "sensor_noise_std_mps2": 0.03}
    assert loads_json(dumps_json(fis)) == fis
    path = tmp_path / "f.fis.json"
    fis_files.save(fis, path)
    back = fis_files.load(path)
    assert back == fis and back.sources == ["drift_vel:1", "force:A"] and back.switches
    assert not back.is_accel_only and back.needs_observer


def test_fis_without_the_new_keys_is_the_thesis_form() -> None:
    # the thesis-form files and the shipped accelerometer-only designs (a *_designed file may read observer states)
    for path in (CONTROLLERS / "miso_thesis_form.fis.json", CONTROLLERS / "miso_starter.fis.json",
                 CONTROLLERS / "miso_starter.fis", *sorted(CONTROLLERS.glob("*_accel_only.fis.json"))):
        fis = fis_files.load(path)
        assert fis.sources == ["accel:1", "accel:2", "accel:3"] and fis.is_accel_only and not fis.needs_observer
        doc = to_dict(fis)
        assert all("source" not in v for v in doc["inputs"]) and all("switch" not in v for v in doc["outputs"])
        assert "observer" not in doc


def test_explicit_default_sources_are_still_the_thesis_form() -> None:
    fis = fis_files.load(CONTROLLERS / "miso_thesis_form.fis.json")
    for i, var in enumerate(fis.inputs):
        var.source = f"accel:{i + 1}"
    assert fis.validate().is_accel_only
    fis.inputs[0].source, fis.inputs[1].source = "accel:2", "accel:1"
    assert not fis.validate().is_accel_only


def test_parse_source() -> None:
    assert parse_source("accel:3") == ("accel", 3)
    assert parse_source("drift:1") == ("drift", 1)
    assert parse_source("drift_vel:12") == ("drift_vel", 12)
    assert parse_source("force:B") == ("force", "B")
    for bad in ("accel:0", "accel", "drift:-1", "vel:1", "force:a", "force:AB", "drift_vel:1.0", " accel:1"):
        with pytest.raises(FISFileError, match="source"):
            parse_source(bad)


def _one_line(exc: pytest.ExceptionInfo[FISFileError]) -> str:
    text = str(exc.value)
    assert "\n" not in text and "Traceback" not in text
    return text


BAD_DOCS = [
    (lambda d: d["inputs"][0].update(source="velocity:1"), r"inputs\[0\]\.source: source 'velocity:1' is not known"),
    (lambda d: d["inputs"][1].update(source=3), r"inputs\[1\]\.source: must be a string"),
    (lambda d: d["inputs"][0].update(source="drift:0"), r"inputs\[0\]\.source"),
    (lambda d: d["inputs"][0].update(switch={"threshold_V": 0.5}), r"inputs\[0\]\.switch: an input cannot switch"),
    (lambda d: d["outputs"][0].update(source="accel:1"), r"outputs\[0\]\.source: an output has no source"),
    (lambda d: d["outputs"][0].update(switch={"threshold_V": 1.5}), r"outputs\[0\]\.switch\.threshold_V: 1\.5 V is "
                                                                    r"outside the output range \[0, 1\.2\]"),
    (lambda d: d["outputs"][0].update(switch={"threshold_V": -0.1}), r"outputs\[0\]\.switch\.threshold_V"),
    (lambda d: d["outputs"][0].update(switch={"threshold_V": float("nan")}),
     r"outputs\[0\]\.switch\.threshold_V: must be a finite number"),
    (lambda d: d["outputs"][0].update(switch={"threshold_V": "0.5"}), r"outputs\[0\]\.switch\.threshold_V"),
    (lambda d: d["outputs"][0].update(switch=0.5), r"outputs\[0\]\.switch: must be \{\"threshold_V\": t\}"),
    (lambda d: d["outputs"][0].update(switch={"threshold": 0.5}), r"outputs\[0\]\.switch: must be"),
    (lambda d: d.update(observer={"ground_accel_std_mps2": float("nan")}),
     r"observer\.ground_accel_std_mps2: must be a positive number"),
    (lambda d: d.update(observer={"sensor_noise_std_mps2": 0}), r"observer\.sensor_noise_std_mps2: must be a positive"),
    (lambda d: d.update(observer={"noise": 1.0}), r"observer: unknown key\(s\) \['noise'\]"),
    (lambda d: d.update(observer=[1.0]), r"observer: must be an object"),
]


@pytest.mark.parametrize(("edit", "message"), BAD_DOCS)
def test_bad_sources_switches_and_observers_name_the_json_path(edit: object, message: str) -> None:
    doc = copy.deepcopy(to_dict(sourced_fis()))
    edit(doc)  # type: ignore[operator]
    with pytest.raises(FISFileError, match=message) as exc:
        from_dict(doc, source="f.fis.json")
    assert _one_line(exc).startswith("f.fis.json: ")


def test_nan_threshold_in_json_text_is_refused() -> None:
    text = dumps_json(sourced_fis()).replace('"threshold_V": 0.6', '"threshold_V": NaN')
    assert "NaN" in text
    with pytest.raises(FISFileError, match=r"outputs\[0\]\.switch\.threshold_V: must be a finite number"):
        loads_json(text, source="x.json")


def test_model_validation_catches_what_the_reader_would() -> None:
    fis = sourced_fis()
    fis.outputs[0].switch_threshold_V = 2.0
    with pytest.raises(FISFileError, match=r"Output1 \('cmd_A_V'\) switch threshold 2 V"):
        fis.validate()
    fis = sourced_fis()
    fis.inputs[0].source = "drift:x"
    with pytest.raises(FISFileError, match=r"Input1 \('drift_vel_1_mps'\): source 'drift:x' is not known"):
        fis.validate()
    fis = sourced_fis()
    fis.observer = {"ground_accel_std_mps2": -1.0}
    with pytest.raises(FISFileError, match=r"observer\.ground_accel_std_mps2=-1\.0 must be a positive"):
        fis.validate()


def test_matlab_export_refuses_sources_and_switches(tmp_path: Path) -> None:
    fis = sourced_fis()
    with pytest.raises(FISFileError, match=r"Input1 \('drift_vel_1_mps'\) reads 'drift_vel:1'.*keep this FIS as .json"):
        dumps_fis(fis)
    for var, i in zip(fis.inputs, (1, 2), strict=True):
        var.source = f"accel:{i}"
    with pytest.raises(FISFileError, match=r"Output1 \('cmd_A_V'\) switches at 0.6 V"):
        fis_files.save(fis, tmp_path / "f.fis")
    assert not (tmp_path / "f.fis").exists()
    fis.outputs[0].switch_threshold_V = None
    assert "[System]" in dumps_fis(fis)  # explicit default sources lose nothing in MATLAB's format


def test_json_stays_version_1_with_the_new_keys() -> None:
    doc = json.loads(dumps_json(sourced_fis()))
    assert doc["format"] == "quakeloop-fis" and doc["version"] == 1
    assert np.isclose(doc["outputs"][0]["switch"]["threshold_V"], 0.6)
