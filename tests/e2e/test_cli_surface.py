"""The CLI's surface: --version, negative numbers, --json / --no-progress / --quiet / --verbose on every
command, errors as JSON with --json, results on stdout and notices on stderr, and what `run` says."""

from __future__ import annotations

import io
import json
import math
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from types import SimpleNamespace

import pytest

from core.cli_common import Parser, show_live_status, show_progress
from runtime.cli import COMMANDS, dispatch
from runtime.run_report import RunTalk, status_line, summary_json, summary_text, timing_verdict

ROOT = Path(__file__).resolve().parents[2]
STARTER = ROOT / "configs" / "controllers" / "miso_starter.fis.json"
RUN = [sys.executable, "-c", "import sys; from runtime.cli import dispatch; sys.exit(dispatch(sys.argv[1:]))", "run"]


def _help(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit) as exit_info:
        dispatch(argv)
    assert exit_info.value.code == 0
    return capsys.readouterr().out


# -- version, negative numbers ---------------------------------------------------------------------------
def test_version_is_the_projects() -> None:
    want = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    script = Path(sys.executable).with_name("quakeloop")
    proc = subprocess.run([str(script), "--version"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stdout.strip() == f"quakeloop {want}"


def test_negative_inputs_as_their_own_argument(capsys: pytest.CaptureFixture[str]) -> None:
    outputs = {}
    for argv in (["--inputs", "-0.3,0.2,0.5"], ["--inputs=-0.3,0.2,0.5"], ["--inputs", "0.3,0.2,0.5"]):
        assert dispatch(["fis", "eval", str(STARTER), *argv, "--json"]) == 0
        outputs[tuple(argv)] = json.loads(capsys.readouterr().out)["outputs"]
    assert outputs[("--inputs", "-0.3,0.2,0.5")] == outputs[("--inputs=-0.3,0.2,0.5",)]
    assert outputs[("--inputs", "-0.3,0.2,0.5")] != outputs[("--inputs", "0.3,0.2,0.5")]  # the sign was used


def test_negative_numbers_in_every_spelling_reach_the_option() -> None:
    p = Parser(prog="t")
    p.add_argument("--x", type=float)
    p.add_argument("--v")
    p.add_argument("--flag", action="store_true")
    for text, want in (("-1", -1.0), ("-0.5", -0.5), ("-.5", -0.5), ("-1e-3", -1e-3), ("-2E3", -2e3)):
        assert p.parse_args(["--x", text]).x == want
    assert p.parse_args(["--v", "-0.3,-0.2", "--flag"]).v == "-0.3,-0.2"


@pytest.mark.parametrize("text", ["nan", "inf", "-inf"])
def test_float_options_refuse_nan_and_inf(text: str) -> None:
    p = Parser(prog="t")
    p.add_argument("--x", type=float)
    with pytest.raises(ValueError, match="finite"):
        p.parse_args(["--x", text])


# -- the same options and errors on every command ------------------------------------------------------------
def _command_argv(name: str) -> list[str]:
    return ["fis", "eval"] if name == "fis" else [name]


@pytest.mark.parametrize("name", [*COMMANDS, "fis convert"])
def test_every_command_has_the_output_options(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    argv = name.split() if " " in name else _command_argv(name)
    text = _help([*argv, "--help"], capsys)
    for option in ("--json", "--no-progress", "--quiet", "--verbose"):
        assert option in text, (name, option)


@pytest.mark.parametrize("name", list(COMMANDS))
def test_every_command_gives_its_errors_as_json_with_json(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    code = dispatch([*_command_argv(name), "--no-such-option", "--json"])
    captured = capsys.readouterr()
    assert code == 2
    doc = json.loads(captured.out)
    assert set(doc) >= {"error", "hint"} and doc["hint"]
    assert "--no-such-option" in doc["error"] or "arguments are required" in doc["error"], doc
    assert len(captured.err.strip().splitlines()) == 1 and "error:" in captured.err


def test_a_file_error_as_json_names_the_file_and_the_fix(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "none.fis.json"
    assert dispatch(["fis", "eval", str(missing), "--inputs", "0,0,0", "--json"]) == 2
    doc = json.loads(capsys.readouterr().out)
    assert str(missing) in doc["error"] and doc["hint"] == "check the path"


def test_without_json_an_error_is_one_line_on_stderr_only(capsys: pytest.CaptureFixture[str]) -> None:
    assert dispatch(["sim", "--no-such-option"]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and len(captured.err.strip().splitlines()) == 1


def test_results_on_stdout_notices_on_stderr(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert dispatch(["fis", "convert", str(STARTER), str(tmp_path / "a.fis")]) == 0
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.startswith(f"wrote {tmp_path / 'a.fis'}")
    assert dispatch(["fis", "convert", str(STARTER), str(tmp_path / "b.fis"), "--json"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["wrote"] == str(tmp_path / "b.fis")
    assert dispatch(["fis", "convert", str(STARTER), str(tmp_path / "c.fis"), "--quiet"]) == 0
    assert capsys.readouterr() == ("", "")
    assert (tmp_path / "c.fis").read_text() == (tmp_path / "a.fis").read_text()


def test_progress_off_with_no_progress_or_quiet_and_live_status_only_on_a_terminal() -> None:
    args = SimpleNamespace(no_progress=False, quiet=False, json=True)
    assert show_progress(args) is True  # bars go to stderr: --json on stdout stays clean
    assert show_progress(SimpleNamespace(no_progress=True)) is False
    assert show_progress(SimpleNamespace(quiet=True)) is False
    assert sys.stderr.isatty() is False  # pytest captures it
    assert show_live_status(args) is False


# -- what `run` says -------------------------------------------------------------------------------------------
def _fake_loop(tick: int, overruns: int, safe: bool, entries: int) -> SimpleNamespace:
    guard = SimpleNamespace(safe=safe, entries=entries, cfg=SimpleNamespace(safe_state="hold-ramp"))
    return SimpleNamespace(tick=tick, guard=guard, sched=SimpleNamespace(overruns=overruns))


def test_status_line_says_elapsed_duration_overruns_and_safe_state() -> None:
    line = status_line(_fake_loop(1499, 3, False, 0), 40.0, 1000)
    assert "1.5 / 40.0 s" in line and "overruns 3" in line and "safe state off" in line
    line = status_line(_fake_loop(1499, 3, True, 2), 40.0, 1000)
    assert "SAFE (hold-ramp)" in line and "entries 2" in line


def test_live_status_runs_only_while_the_loop_runs() -> None:
    said, stream = [], io.StringIO()
    talk = RunTalk(said.append, live=True, stream=stream)
    loop = _fake_loop(499, 0, False, 0)
    talk.stage("compiling")
    talk.loop_started(loop, 2001, 1000)
    time.sleep(1.2)
    talk.loop_ended()
    text = stream.getvalue()
    assert text.count("0.5 / 2.0 s") >= 1 and text.endswith("\r\x1b[2K")
    assert said[0].startswith("setup: compiling") and said[1].startswith("loop started: 2001 ticks at 1000 Hz")
    quiet = io.StringIO()
    talk = RunTalk(said.append, live=False, stream=quiet)
    talk.loop_started(loop, 10, 1000)
    talk.loop_ended()
    assert quiet.getvalue() == ""


@pytest.mark.parametrize(("overruns", "p99_us", "met"), [(0, 50.0, True), (1, 99.0, True), (2, 50.0, False),
                                                         (0, 101.0, False), (0, float("nan"), False)])
def test_timing_budget_from_overruns_and_lateness(overruns: int, p99_us: float, met: bool) -> None:
    got, text = timing_verdict({"ticks": 1000, "overruns": overruns, "lateness_us": {"p99": p99_us}}, 1000)
    assert got is met and ("MET" if met else "MISSED") in text and "budget 100 us" in text


def test_timing_budget_does_not_apply_in_lockstep() -> None:
    assert timing_verdict({"lockstep": True, "ticks": 10, "overruns": 0}, 1000)[0] is None


def test_summary_json_is_strict_and_verbose_adds_detail() -> None:
    s = {"ticks": 10, "overruns": 0, "lateness_us": {"p50": math.nan, "p99": math.nan, "max": math.nan},
         "J1": 0.5, "J2": 0.9, "J3": 0.6, "J4": 1.1, "peak_drift_mm": 6.5, "peak_drift_story": 1,
         "peak_accel_mps2": 1.2, "peak_accel_floor": 3, "lockstep": True, "realtime": {"sched": "SCHED_OTHER"},
         "stop_reason": "done", "controller": "c", "safe_state_entries": 0, "gc": None, "tup": (1, 2)}
    doc = json.loads(summary_json(s))
    assert doc["lateness_us"] == {"p50": None, "p99": None, "max": None} and doc["tup"] == [1, 2]
    short, long = summary_text(s, 1000), summary_text(s, 1000, verbose=True)
    assert short.startswith("verdict: OK") and "detail:" not in short and "detail:" in long


def test_run_says_its_stages_and_leads_with_the_verdict(tmp_path: Path) -> None:
    """Not a terminal: stages and notices on stderr, no live line; the summary on stdout; an export that fails
    after the run still leaves the summary printed, then one error line and exit 2."""
    cmd = [*RUN, "--bus", f"virtual:surface-{tmp_path.name}", "--lockstep", "--duration", "1", "--controller",
           "passive-on", "--record-dir", str(tmp_path / "rec"), "--export-csv", "/proc/quakeloop-run.csv"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    out, err = proc.stdout, proc.stderr
    assert out.startswith("verdict: OK - 1001 ticks"), out
    for words in ("timing budget: not applicable (lockstep", "J1", "peak interstory drift", "story",
                  "J2", "peak floor acceleration", "floor", "J3  ", "RMS interstory drift", "J4",
                  "RMS floor acceleration", "real time granted: loop SCHED_OTHER"):
        assert words in out, words
    for words in ("setup: loading the rig", "setup: compiling the controller's kernels",
                  "setup: starting the telemetry (thread)", "setup: starting the plant (thread) and its kernels",
                  "loop started: 1001 ticks at 1000 Hz"):
        assert words in err, words
    assert "\r" not in err
    assert err.strip().splitlines()[-1].startswith("quakeloop run: error: --export-csv /proc/quakeloop-run.csv")
    assert (tmp_path / "rec").is_dir()


def test_run_json_carries_the_whole_summary(tmp_path: Path) -> None:
    cmd = [*RUN, "--bus", f"virtual:surface-json-{tmp_path.name}", "--lockstep", "--duration", "0.5",
           "--controller", "passive-off", "--record-dir", str(tmp_path / "rec"), "--json"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 1
    doc = json.loads(lines[0])
    recorded = json.loads((tmp_path / "rec" / "summary.json").read_text())
    assert set(doc) >= set(recorded), set(recorded) - set(doc)
    assert len(doc) >= 30
    for key in ("J1", "J2", "J3", "J4", "peak_drift_story", "peak_accel_floor", "realtime", "setup_stages_s",
                "wall_s", "stop_reason", "record_dir"):
        assert key in doc, key
    assert doc["ticks"] == 501 and doc["record_dir"] == str(tmp_path / "rec")
