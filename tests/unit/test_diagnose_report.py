"""The diagnosis report's page, rendered from result dicts shaped like the JSON contract (including the keys a
newer diagnosis adds): the verdict and gain lead, nothing is shown as a Python repr, channels get units."""

from __future__ import annotations

import re
from html.parser import HTMLParser

from analysis.diagnose.report import label, render_html

BASE = {
    "cause": "stiffness_change", "location": "story 2", "frequency_hz": None, "parameters": {"factor": 0.8500212},
    "evidence": "held-out whitened residual J=536 -> 1.1",
    "ranked": [{"cause": "stiffness_change", "location": "story 2", "score": 1.1099},
               {"cause": "sensor_gain", "location": "damper_A_force_N", "score": 495.57},
               {"cause": "none", "location": None, "score": 536.05}],
    "gain": {"metric": "nrmse", "before": 0.2442, "after": 0.01326, "improvement": 0.9457},
    "extension_effects": ["stiffness_change:story=2,factor=0.85002"],
    "comparison": {"split": {"fit_s": 4.8, "heldout_s": 3.2}, "mode": "structure driven by measured forces",
                   "channels": {"accel_3_mps2": {"nrmse_heldout_nominal": 0.156, "nrmse_heldout_extended": 0.0102},
                                "damper_A_force_N": {"nrmse_heldout_nominal": 0.404, "nrmse_heldout_extended": 0.012}},
                   "modes_measured": [[1.438, 0.348], [3.688, 0.0792]], "modes_note": "",
                   "residual_tests": {"accel_3_mps2": {"bound_99": 0.1288, "max_crosscorr": {"ground": [0.5, 0.15]}}},
                   "frame_identification": {}},
    "warnings": [], "seconds": 15.3,
}


class _Text(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.parts: list[str] = []

    def handle_data(self, data: str) -> None:
        self.parts.append(data)


def _text(page: str) -> str:
    p = _Text()
    p.feed(page)
    return " ".join(p.parts)


def _no_reprs(text: str) -> None:
    for pattern in (r"\bNone\b", r"\{\}", r"\[\[", r"\{'", r"\['", r"\bTrue\b", r"\bFalse\b", r"\bnan\b"):
        assert not re.search(pattern, text), (pattern, text)


def test_the_verdict_and_gain_lead_and_nothing_is_a_repr() -> None:
    page = render_html(BASE, [("Spectra", "spectra.png", "PSD of each floor")], title="t")
    text = _text(page)
    _no_reprs(text)
    assert text.index("Verdict: stiffness change at story 2") < text.index("Gain on the held-out data") \
        < text.index("Candidate causes") < text.index("Per channel")
    assert "NRMSE 0.2442 → 0.01326 (94.57 % better)" in text
    assert "floor 3 acceleration (m/s²)" in text and "damper A force (N)" in text  # channels named, with units
    assert "frequency (Hz)" in text and "damping ratio" in text  # the modes as a labelled table
    assert '<img src="spectra.png"' in page and "PSD of each floor" in text


def test_unexplained_a_damper_verdict_warnings_and_unknown_keys_render_generically() -> None:
    result = dict(BASE, cause="unexplained", location=None, parameters={},
                  damper={"cause": "actuator_lag", "parameters": {"tau_s": 0.012},
                          "gain": {"metric": "nrmse", "before": 0.4, "after": 0.1, "improvement": 0.75}},
                  warnings=["parameter factor at its bound 0.5", "3 row(s) marked gap=1"],
                  comparison=dict(BASE["comparison"], folds=[{"fit": [0.0, 2.0], "test": [2.0, 3.0]}],
                                  new_flag=True, nothing=None))
    text = _text(render_html(result))
    _no_reprs(text)
    assert "Unexplained: the nominal model does not explain the data" in text
    assert "Damper verdict: actuator lag" in text and "tau (s)" in text and "75 % better" in text
    assert "parameter factor at its bound 0.5" in text and "3 row(s) marked gap=1" in text
    assert "new flag" in text and "yes" in text and "folds" in text


def test_labels_carry_units() -> None:
    assert label("accel_2_mps2") == "floor 2 acceleration (m/s²)"
    assert label("damper_B_cmd_V") == "damper B command (V)"
    assert label("ground_accel_mps2") == "ground acceleration (m/s²)"
    assert label("fit_s") == "fit (s)" and label("nrmse_heldout_nominal") == "NRMSE heldout nominal"
