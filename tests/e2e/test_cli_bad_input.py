"""Bad input never gives a traceback: one test per input a careless user (or an attacker) gives the CLI.

Each goes through the real dispatcher and must come back as exit code 2 with one error line on stderr
naming the thing at fault. The memory cases run in a child process under an address-space limit, so a
reader that slurps a 2 GB file or allocates from a count in the file fails the test instead of the machine.
"""

from __future__ import annotations

import json
import math
import os
import re
import resource
import subprocess
import sys
from pathlib import Path

import pytest

from runtime.cli import dispatch

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"
STARTER_JSON = CONFIGS / "controllers" / "miso_starter.fis.json"
STARTER_FIS = CONFIGS / "controllers" / "miso_starter.fis"
#: the address-space bound of the memory tests' child (numpy + numba import inside it comfortably)
CHILD_MEMORY_BYTES = 3 << 30


def bad(argv: list[str], capsys: pytest.CaptureFixture[str], *needles: str) -> str:
    """dispatch(argv) must exit 2 with one stderr line containing every needle (case-insensitive)."""
    code = dispatch(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1, err
    for needle in needles:
        assert needle.lower() in err.lower(), err
    return err


def rig_variant(tmp_path: Path, runtime: dict[str, str] | None = None, dbc: str | None = None) -> Path:
    """configs/rig.toml with [runtime] keys replaced (raw TOML values) or another dbc, in tmp_path."""
    text = (CONFIGS / "rig.toml").read_text()
    text = text.replace('system = "miso"', f'system = "{CONFIGS / "systems" / "miso.toml"}"')
    text = text.replace('dbc = "quakeloop.dbc"', f'dbc = "{dbc or CONFIGS / "quakeloop.dbc"}"')
    for key, value in (runtime or {}).items():
        text, n = re.subn(rf"^{key} = \S+", f"{key} = {value}", text, flags=re.M)
        assert n == 1, key
    path = tmp_path / "rig.toml"
    path.write_text(text)
    return path


def latin1(tmp_path: Path, name: str, source: Path) -> Path:
    """A copy of ``source`` with one non-UTF-8 byte (Latin-1 'e acute') in a comment or description."""
    path = tmp_path / name
    path.write_bytes(b"# caf\xe9\n" + source.read_bytes() if source.suffix == ".toml"
                     else source.read_bytes().replace(b'"description": "', b'"description": "caf\xe9 ', 1))
    return path


# -- non-UTF-8 files -------------------------------------------------------------------------------------
def test_non_utf8_fis_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = latin1(tmp_path, "c.fis.json", STARTER_JSON)
    assert b"\xe9" in path.read_bytes()
    bad(["fis", "eval", str(path), "--inputs", "0,0,0"], capsys, "UTF-8", "c.fis.json")


def test_non_utf8_system_toml(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = latin1(tmp_path, "sys.toml", CONFIGS / "systems" / "miso.toml")
    bad(["model", "--config", str(path)], capsys, "UTF-8", "sys.toml")


def test_non_utf8_rig_toml(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = latin1(tmp_path, "rig.toml", rig_variant(tmp_path))
    bad(["plant", "--rig", str(path)], capsys, "UTF-8", "rig.toml")


def test_non_utf8_controller_and_damper_toml(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    law = latin1(tmp_path, "law.toml", CONFIGS / "controllers" / "clipped_optimal_miso.toml")
    bad(["sim", "--controller", str(law)], capsys, "UTF-8", "law.toml", "controller config")
    damper = latin1(tmp_path, "damper.toml", CONFIGS / "dampers" / "damper_A.toml")
    system = tmp_path / "sys.toml"
    system.write_text((CONFIGS / "systems" / "miso.toml").read_text()
                      .replace('"../structures/', f'"{CONFIGS / "structures"}/')
                      .replace('"../dampers/damper_A.toml"', f'"{damper}"'))
    assert str(damper) in system.read_text()
    bad(["model", "--config", str(system)], capsys, "UTF-8", "damper.toml", "damper file")


@pytest.mark.parametrize(("text", "needles"), [
    ("law = \n", ("not valid TOML", "line 1")),
    (None, ("is a directory",)),
])
def test_broken_controller_toml(tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str | None,
                                needles: tuple[str, ...]) -> None:
    path = tmp_path / "law.toml"
    if text is None:
        path.mkdir()
    else:
        path.write_text(text)
    bad(["sim", "--controller", str(path)], capsys, "law.toml", *needles)


def test_non_utf8_measured_csv(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "m.csv"
    path.write_bytes(b"# caf\xe9\ntime_s,ground_accel_mps2\n0,0\n")
    bad(["diagnose", str(path)], capsys, "UTF-8", "m.csv")


# -- directories and odd paths where a file is wanted, and the reverse -------------------------------------
def test_directory_as_measured_csv(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad(["diagnose", str(tmp_path)], capsys, "directory")


def test_directory_as_identify_csv(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad(["identify", str(tmp_path), "--gen", "1", "--pop", "4"], capsys, "directory")


def test_device_as_measured_csv(capsys: pytest.CaptureFixture[str]) -> None:
    bad(["diagnose", "/dev/null"], capsys, "not a regular file")


def test_directory_as_rig(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad(["plant", "--rig", str(tmp_path)], capsys, "directory")
    bad(["run", "--rig", str(tmp_path)], capsys, "directory")


def test_directory_as_damper_test_csv(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad(["diagnose", "--damper-test", str(tmp_path)], capsys, "directory")


def test_directory_as_out(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad(["characterize", "--damper", "A", "--out", str(tmp_path)], capsys, "--out", "directory")
    bad(["tune", "--out", str(tmp_path), "--gen", "1", "--pop", "4"], capsys, "--out", "directory")
    bad(["fis", "convert", str(STARTER_JSON), str(tmp_path)], capsys, "directory")


def test_file_as_plot_report_and_record_dir(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    afile = tmp_path / "a.txt"
    afile.write_text("x")
    bad(["sim", "--plot", str(afile)], capsys, "--plot", "not a directory")
    bad(["sweep", "--plot", str(afile)], capsys, "--plot", "not a directory")
    bad(["diagnose", "x.csv", "--report", str(afile)], capsys, "--report", "not a directory")
    bad(["run", "--record-dir", str(afile)], capsys, "--record-dir", "not a directory")
    bad(["run", "--record-dir", str(afile / "sub")], capsys, "--record-dir", "not a directory")


def test_out_under_a_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    afile = tmp_path / "a.txt"
    afile.write_text("x")
    bad(["characterize", "--damper", "A", "--out", str(afile / "d.json")], capsys, "--out", "not a directory")


def test_export_csv_to_a_directory_is_refused_before_the_run(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    bad(["run", "--export-csv", str(tmp_path)], capsys, "--export-csv", "directory")


# -- numbers -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("argv", [
    ["run", "--duration", "nan"],
    ["run", "--duration", "inf"],
    ["characterize", "--damper", "A", "--out", "x.json", "--duration", "nan"],
    ["tune", "--duration-s", "nan"],
    ["sim", "--pga-gal", "nan"],
    ["plant", "--duration", "nan"],
])
def test_nan_and_inf_numbers(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    bad(argv, capsys, "finite")


def test_negative_seed(capsys: pytest.CaptureFixture[str]) -> None:
    bad(["sim", "--seed", "-1"], capsys, "--seed", "0..")


def test_rerun_serve_port_not_a_number(capsys: pytest.CaptureFixture[str]) -> None:
    bad(["run", "--rerun", "serve", "abc"], capsys, "--rerun serve abc", "port")


def test_rerun_unknown_mode(capsys: pytest.CaptureFixture[str]) -> None:
    bad(["run", "--rerun", "broadcast"], capsys, "--rerun broadcast")


def test_identify_population_beyond_memory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad(["identify", str(tmp_path / "x.csv"), "--pop", "100000000"], capsys, "--pop", "out of range")


def test_tune_population_beyond_memory(capsys: pytest.CaptureFixture[str]) -> None:
    bad(["tune", "--pop", "100000000"], capsys, "--pop", "out of range")


# -- hostile FIS documents ---------------------------------------------------------------------------------
def _fis_doc() -> dict:
    return json.loads(STARTER_JSON.read_text())


def test_deeply_nested_json_fis(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "deep.json"
    path.write_text("[" * 100_000 + "]" * 100_000)
    bad(["fis", "eval", str(path), "--inputs", "0,0,0"], capsys, "nested")


def test_5000_digit_integer_in_fis(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "big.json"
    text = json.dumps(_fis_doc()).replace('"version": 1', '"version": ' + "9" * 5000, 1)
    assert "9" * 5000 in text
    path.write_text(text)
    err = bad(["fis", "eval", str(path), "--inputs", "0,0,0"], capsys, "number")
    assert len(err) < 300  # the number itself is not echoed


def test_connection_as_a_list_in_fis(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    doc = _fis_doc()
    doc["rules"][0]["connection"] = ["and"]
    path = tmp_path / "conn.json"
    path.write_text(json.dumps(doc))
    bad(["fis", "eval", str(path), "--inputs", "0,0,0"], capsys, "rules[0].connection")


# -- rig [runtime] values ----------------------------------------------------------------------------------
@pytest.mark.parametrize(("key", "value"), [
    ("hold_ramp_s", "inf"), ("hold_ramp_s", "nan"), ("telemetry_queue", "100_000_000_000"),
    ("stale_ticks", "1_000_000_000_000"), ("overrun_streak", "0"),
])
def test_rig_runtime_value_out_of_range(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                        key: str, value: str) -> None:
    rig = rig_variant(tmp_path, {key: value})
    bad(["plant", "--rig", str(rig)], capsys, key)


def test_dbc_path_that_is_a_directory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rig = rig_variant(tmp_path, dbc=str(tmp_path))
    bad(["plant", "--rig", str(rig)], capsys, "DBC", "directory")


# -- measured data -----------------------------------------------------------------------------------------
def test_twenty_row_csv_with_time_in_ns(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "ns.csv"
    rows = ["time_s,ground_accel_mps2,accel_1_mps2,accel_2_mps2,accel_3_mps2,damper_A_force_N,damper_A_cmd_V"]
    rows += [f"{k * 1_000_000},0.01,0.02,0.03,0.04,10,0.5" for k in range(20)]  # 1 ms steps written in ns
    path.write_text("\n".join(rows) + "\n")
    bad(["diagnose", str(path)], capsys, "time_s")


# -- memory: limits before reading, counts before allocating -----------------------------------------------
def _limited_child(argv: list[str]) -> subprocess.CompletedProcess[str]:
    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (CHILD_MEMORY_BYTES, CHILD_MEMORY_BYTES))

    code = "import sys; from runtime.cli import dispatch; sys.exit(dispatch(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, *argv], cwd=ROOT, capture_output=True, text=True,
                          timeout=120, preexec_fn=limit, env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})


def _assert_one_line_error(proc: subprocess.CompletedProcess[str], *needles: str) -> None:
    err = proc.stderr.strip()
    assert proc.returncode == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle.lower() in err.lower(), err


def _sparse(path: Path, size: int, head: bytes) -> Path:
    with path.open("wb") as fh:
        fh.write(head)
        fh.truncate(size)  # a hole: 2 GB on paper, a few kB on disk
    return path


@pytest.mark.parametrize(("name", "argv_of"), [
    ("big.fis", lambda p: ["fis", "eval", str(p), "--inputs", "0,0,0"]),
    ("big.json", lambda p: ["fis", "eval", str(p), "--inputs", "0,0,0"]),
    ("big.toml", lambda p: ["model", "--config", str(p)]),
    ("big.csv", lambda p: ["diagnose", str(p)]),
])
def test_two_gigabyte_sparse_file_is_refused_before_reading(tmp_path: Path, name: str, argv_of) -> None:  # noqa: ANN001
    path = _sparse(tmp_path / name, 2 << 30, b"[System]\nName='x" if name.endswith(".fis") else b"# x")
    proc = _limited_child(argv_of(path))
    _assert_one_line_error(proc, "limit", name)
    assert len(proc.stderr) < 400


def test_num_inputs_1e8_in_a_small_fis_is_refused_before_allocating(tmp_path: Path) -> None:
    text = STARTER_FIS.read_text()
    text, n = re.subn(r"^NumInputs=\d+", "NumInputs=100000000", text, flags=re.M)
    assert n == 1
    path = tmp_path / "many.fis"
    path.write_text(text)
    assert path.stat().st_size < 8192
    _assert_one_line_error(_limited_child(["fis", "eval", str(path), "--inputs", "0,0,0"]), "NumInputs=100000000")


def test_half_a_second_of_measured_data_is_too_short_to_diagnose(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "short.csv"
    rows = ["time_s,ground_accel_mps2,accel_1_mps2,accel_2_mps2,accel_3_mps2,damper_A_force_N,damper_A_cmd_V"]
    rows += [f"{k * 1e-3:.3f},{0.5 * math.sin(12e-3 * k):.6f},0.1,0.2,0.3,{100 * math.sin(12e-3 * k):.3f},0.5"
             for k in range(500)]
    path.write_text("\n".join(rows) + "\n")
    bad(["diagnose", str(path)], capsys, "0.5 s of data", "at least")


def test_writing_where_the_kernel_refuses_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    """A path that passes the up-front checks but fails when written (here /proc) is still one line."""
    bad(["fis", "convert", str(STARTER_JSON), "/proc/quakeloop-convert.fis"], capsys,
        "/proc/quakeloop-convert.fis")


def test_directory_as_damper_data(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad(["characterize", "--damper", "x", "--data", str(tmp_path), "--out", str(tmp_path / "d.json")], capsys,
        "directory")


def test_non_utf8_controller_for_deploy(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from runtime.deploy.standin import make_lab  # a rig with a [deploy] section and a throwaway PKI

    lab = make_lab(tmp_path / "lab", base_rig=str(CONFIGS / "rig.toml"))
    path = latin1(tmp_path, "c.fis.json", STARTER_JSON)
    bad(["deploy", str(path), "--rig", str(lab["rig_toml"]), "--dry-run"], capsys, "UTF-8", "c.fis.json")


SWITCH_JSON = CONFIGS / "controllers" / "miso_observer_switch.fis.json"


@pytest.mark.parametrize(("edit", "needles"), [
    (lambda d: d["inputs"][0].update(source="velocity:1"), ("inputs[0].source", "velocity:1", "drift_vel:N")),
    (lambda d: d["inputs"][0].update(source="drift_vel:7"), ("inputs[0].source='drift_vel:7'", "3 stories")),
    (lambda d: d["inputs"][1].update(source="force:B"), ("inputs[1].source='force:B'", "dampers A")),
    (lambda d: d["outputs"][0].update(switch={"threshold_V": 2.0}), ("outputs[0].switch.threshold_V",
                                                                     "outside the output range")),
    (lambda d: d.update(observer={"ground_accel_std_mps2": -1}), ("observer.ground_accel_std_mps2", "positive")),
])
def test_sim_and_evaluate_refuse_bad_sources_in_one_line(edit, needles, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    doc = json.loads(SWITCH_JSON.read_text())
    edit(doc)
    path = tmp_path / "bad.fis.json"
    path.write_text(json.dumps(doc))
    bad(["sim", "--config", "miso", "--controller", str(path), "--record", "el_centro"], capsys, *needles)
    bad(["evaluate", "--config", "miso", "--controller", str(path), "--records", "el_centro"], capsys, *needles)
