"""``quakeloop fis eval`` and ``quakeloop fis convert`` through the real dispatcher (and one real process)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import fis as fis_files
from fis.compiled import CompiledFIS
from runtime.cli import dispatch

STARTER = Path(__file__).resolve().parents[2] / "configs" / "controllers" / "miso_starter.fis.json"


def test_eval_json_with_rules_matches_the_evaluator(capsys: pytest.CaptureFixture[str]) -> None:
    assert dispatch(["fis", "eval", str(STARTER), "--inputs", "0.3,-0.2,0.5", "--json", "--rules"]) == 0
    doc = json.loads(capsys.readouterr().out)
    compiled = CompiledFIS(fis_files.load(STARTER))
    want = compiled.evaluate([0.3, -0.2, 0.5])
    assert doc["outputs"] == pytest.approx(list(want), abs=1e-12)
    assert doc["firing"] == pytest.approx(list(compiled.firing), abs=1e-12)


def test_eval_text_names_each_output(capsys: pytest.CaptureFixture[str]) -> None:
    assert dispatch(["fis", "eval", str(STARTER), "--inputs", "0,0,0"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and out[0].startswith("volt_A = ")
    assert 0.0 <= float(out[0].split("=")[1]) < 0.35


def test_convert_round_trip_keeps_the_fis(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    fis_path, json_path = tmp_path / "c.fis", tmp_path / "c.json"
    assert dispatch(["fis", "convert", str(STARTER), str(fis_path)]) == 0
    assert dispatch(["fis", "convert", str(fis_path), str(json_path)]) == 0
    assert fis_path.read_text().splitlines()[0].startswith("%")
    assert fis_files.load(json_path) == fis_files.load(STARTER)
    assert "wrote" in capsys.readouterr().err


@pytest.mark.parametrize(("argv", "needle"), [
    (["eval", str(STARTER), "--inputs", "0.3,-0.2"], "--inputs has 2 values but the FIS has 3 inputs"),
    (["eval", str(STARTER), "--inputs", "a,b,c"], "give comma-separated numbers"),
    (["eval", "/nonexistent/x.fis", "--inputs", "1,2,3"], "cannot read"),
    (["eval", str(STARTER)], "--inputs"),
    (["convert", str(STARTER), "out.txt"], "unknown FIS file extension '.txt'"),
])
def test_errors_are_one_line_and_exit_2(argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert dispatch(["fis", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("quakeloop fis: error: ") and needle in err


def test_broken_file_error_names_the_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "broken.fis"
    text = (STARTER.with_suffix("")).read_text().replace("Range=[-1 1]", "Range=[1 -1]", 1)
    path.write_text(text)
    line = next(n for n, row in enumerate(text.splitlines(), 1) if row == "Range=[1 -1]")
    assert dispatch(["fis", "eval", str(path), "--inputs", "0,0,0"]) == 2
    assert f"broken.fis:{line}: [Input1] Range=[1 -1]: need lo < hi" in capsys.readouterr().err


def test_real_console_entry_point() -> None:
    exe = Path(sys.executable).with_name("quakeloop")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-c", "from runtime.cli import main; main()"]
    done = subprocess.run([*cmd, "fis", "eval", str(STARTER), "--inputs", "0.5,0.8,1.0", "--json"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    volts = json.loads(done.stdout)["outputs"]
    assert len(volts) == 1 and 1.0 < volts[0] <= 1.2 and np.isfinite(volts[0])


SWITCH = STARTER.with_name("miso_observer_switch.fis.json")


@pytest.mark.parametrize(("inputs", "command"), [("0.1,-500", 1.2), ("-0.1,500", 1.2), ("0.1,500", 0.0),
                                                 ("0,-500", 0.0)])
def test_eval_of_a_sourced_switching_fis_takes_the_features(inputs: str, command: float,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    """drift_vel:1 (m/s) and force:A (N) in the FIS's order; on when they differ in sign."""
    assert dispatch(["fis", "eval", str(SWITCH), "--inputs", inputs, "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["sources"] == ["drift_vel:1", "force:A"] and doc["commands"] == [command]
    assert doc["outputs"] == [command]  # crisp rules: the Sugeno output is already 0 or 1.2
    assert dispatch(["fis", "eval", str(SWITCH), "--inputs", inputs]) == 0
    assert capsys.readouterr().out.strip() == (f"cmd_A_V = {command:.6g} (FIS output {command:.6g}, "
                                               "switches at 0.6 V)")


def test_convert_to_matlab_refuses_sources(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert dispatch(["fis", "convert", str(SWITCH), str(tmp_path / "s.fis")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "reads 'drift_vel:1', which MATLAB's .fis format cannot record" in err
    assert not (tmp_path / "s.fis").exists()
