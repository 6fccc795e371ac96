"""Fuzzing the CLI's file inputs: every mutated file gives exit 0 or one error line with exit 2, within a memory bound.

A seeded generator (reproducible: the seed and the case number are in every failure message) mutates the
shipped FIS JSON, MATLAB .fis, rig TOML and system TOML, and a synthetic measured-data CSV: bytes flipped
(non-UTF-8 included), lines cut, doubled, swapped, numbers replaced by nan / inf / huge / negative values /
the wrong type, and JSON nodes replaced by hostile values (deep nesting, 5000-digit integers, long strings).
All cases run through the real dispatcher in one child process under RLIMIT_AS, so a reader that allocates
from a count in a file or slurps a big file fails the test instead of the machine.
"""

from __future__ import annotations

import json
import math
import os
import random
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"
CHILD = Path(__file__).resolve().with_name("cli_fuzz_child.py")
SEED = 20_061_218
LIMIT_BYTES = 3 << 30
#: cases per kind of file: about a minute of CPU in all on an idle 2-core machine
N_CASES = {"fis_json": 60, "fis_matlab": 60, "rig_toml": 40, "system_toml": 40, "measured_csv": 24}
pytestmark = pytest.mark.timeout(900)

HOSTILE_NUMBERS = ["nan", "inf", "-inf", "-1", "0", "-0.0", "1e308", "-1e308", "1e-320", "99999999999999999999",
                   "1_0", "0x10", "1e99999", '""', "[]", "{}", "true", "'x'", "9" * 5000]
HOSTILE_LINES = ["[System]", "[Rules]", "[Input1]", "NumInputs=100000000", "NumMFs=100000000", "[[floors]]",
                 "[runtime]", "stale_ticks = 1000000000000", "telemetry_queue = 100000000000", "hold_ramp_s = nan",
                 "x" * 5000, "= =", "\x00\x01\x02", "dbc = \"/\"", "system = \"/dev/null\"", "#" * 100, "a,b,c"]


def _mutate_text(rng: random.Random, data: bytes) -> tuple[bytes, str]:
    """One random text-level change; returns (new bytes, what was done)."""
    lines = data.split(b"\n")
    kind = rng.randrange(7)
    if kind == 0 and data:
        i = rng.randrange(len(data))
        return data[:i] + bytes([rng.randrange(256)]) + data[i + 1:], f"byte {i} flipped"
    if kind == 1 and data:
        i = rng.randrange(len(data))
        return data[:i], f"cut at byte {i}"
    if kind == 2 and len(lines) > 1:
        i = rng.randrange(len(lines))
        return b"\n".join(lines[:i] + lines[i + 1:]), f"line {i} deleted"
    if kind == 3:
        i = rng.randrange(len(lines))
        return b"\n".join(lines[:i + 1] + lines[i:]), f"line {i} doubled"
    if kind == 4:
        numbers = list(re.finditer(rb"-?\d+(\.\d+)?([eE][-+]?\d+)?", data))
        if numbers:
            m = rng.choice(numbers)
            new = rng.choice(HOSTILE_NUMBERS).encode()
            return data[:m.start()] + new + data[m.end():], f"number at {m.start()} -> {new[:20]!r}"
    if kind == 5:
        i = rng.randrange(len(lines) + 1)
        line = rng.choice(HOSTILE_LINES).encode()
        return b"\n".join(lines[:i] + [line] + lines[i:]), f"line {line[:20]!r} inserted at {i}"
    i, j = rng.randrange(len(lines)), rng.randrange(len(lines))
    lines[i], lines[j] = lines[j], lines[i]
    return b"\n".join(lines), f"lines {i} and {j} swapped"


def _hostile_json_value(rng: random.Random) -> tuple[object, str]:
    choice = rng.randrange(8)
    values: list[tuple[object, str]] = [
        (None, "null"), (-1, "-1"), (["and"], "a list"), ("x" * 10_000, "a 10k string"), ({}, "an empty object"),
        (True, "true"), (1e308, "1e308"), (10 ** 30, "10**30")]
    return values[choice]


def _mutate_json(rng: random.Random, data: bytes) -> tuple[bytes, str]:
    """Replace one node of the document by a hostile value, or nest it deeply, or give a 5000-digit number."""
    try:
        doc = json.loads(data)
    except (ValueError, RecursionError):  # an earlier mutation broke the JSON: mutate the text instead
        return _mutate_text(rng, data)
    path: list[object] = []
    node: object = doc
    while isinstance(node, dict | list) and node and rng.random() < 0.8:
        key = rng.choice(list(node)) if isinstance(node, dict) else rng.randrange(len(node))
        path.append(key)
        node = node[key]  # type: ignore[index]
    if not path:
        return b"[" * 50_000 + b"]" * 50_000, "nested 50,000 deep"
    parent = doc
    for key in path[:-1]:
        parent = parent[key]  # type: ignore[index]
    marker = "@@BIG@@"
    if rng.random() < 0.15:
        value, what = marker, "a 5000-digit integer"
    else:
        value, what = _hostile_json_value(rng)
    parent[path[-1]] = value  # type: ignore[index]
    text = json.dumps(doc).replace(f'"{marker}"', "9" * 5000)
    return text.encode(), f"{'/'.join(map(str, path))} -> {what}"


def _mutate_cell(rng: random.Random, data: bytes) -> tuple[bytes, str]:
    """One CSV cell (not the header) replaced by a hostile number, an empty cell or text."""
    lines = data.split(b"\n")
    i = rng.randrange(1, max(len(lines) - 1, 2))
    cells = lines[i].split(b",")
    j = rng.randrange(len(cells))
    cells[j] = rng.choice([*HOSTILE_NUMBERS[:12], "", "NaN", "x"]).encode()
    lines[i] = b",".join(cells)
    return b"\n".join(lines), f"row {i} cell {j} -> {cells[j][:20]!r}"


def _measured_csv() -> bytes:
    """3.5 s at 1 kHz of a plausible measured run (smooth, in SI units), MISO columns: long enough to judge."""
    rows = ["time_s,ground_accel_mps2,accel_1_mps2,accel_2_mps2,accel_3_mps2,damper_A_force_N,damper_A_cmd_V"]
    for k in range(3500):
        t = k * 1e-3
        g = 0.8 * math.sin(2 * math.pi * 1.5 * t) * math.exp(-0.3 * t)
        rows.append(f"{t:.3f},{g:.6f},{1.2 * g:.6f},{1.5 * g:.6f},{1.8 * g:.6f},{400 * g:.3f},{0.6:.3f}")
    return ("\n".join(rows) + "\n").encode()


def _rig_toml() -> bytes:
    text = (CONFIGS / "rig.toml").read_text()
    text = text.replace('system = "miso"', f'system = "{CONFIGS / "systems" / "miso.toml"}"')
    text = text.replace('dbc = "quakeloop.dbc"', f'dbc = "{CONFIGS / "quakeloop.dbc"}"')
    return text.encode()


def _system_toml() -> bytes:
    text = (CONFIGS / "systems" / "miso.toml").read_text()
    return text.replace("../", f"{CONFIGS}/").encode()


#: kind -> (file suffix, base document, mutators, argv for a path)
KINDS: dict[str, tuple[str, Callable[[], bytes], tuple, Callable[[str], list[str]]]] = {
    "fis_json": (".json", lambda: (CONFIGS / "controllers" / "miso_starter.fis.json").read_bytes(),
                 (_mutate_text, _mutate_json), lambda p: ["fis", "eval", p, "--inputs", "0.1,-0.2,0.3"]),
    "fis_matlab": (".fis", lambda: (CONFIGS / "controllers" / "miso_starter.fis").read_bytes(), (_mutate_text,),
                   lambda p: ["fis", "eval", p, "--inputs", "0.1,-0.2,0.3"]),
    # a valid rig gets as far as the bus, which does not exist: exit 2 with the bus named
    "rig_toml": (".toml", _rig_toml, (_mutate_text,), lambda p: ["plant", "--rig", p, "--bus", "nosuchcan9"]),
    "system_toml": (".toml", _system_toml, (_mutate_text,), lambda p: ["model", "--config", p]),
    "measured_csv": (".csv", _measured_csv, (_mutate_cell, _mutate_cell, _mutate_text),
                     lambda p: ["diagnose", p, "--json"]),
}


def _cases(tmp_path: Path) -> list[tuple[str, str, list[str]]]:
    """(label, what was mutated, argv) for every case; the files are written under tmp_path."""
    rng = random.Random(SEED)
    cases = []
    for kind, (suffix, base_of, mutators, argv_of) in KINDS.items():
        base = base_of()
        for n in range(N_CASES[kind]):
            data, what = base, []
            for _ in range(rng.randint(1, 3)):
                mutate = rng.choice(mutators)
                data, step = mutate(rng, data)
                what.append(step)
            path = tmp_path / f"{kind}_{n}{suffix}"
            path.write_bytes(data)
            cases.append((f"{kind} #{n} (seed {SEED})", "; ".join(what), argv_of(str(path))))
    return cases


def _run_child(argvs: list[list[str]]) -> list[dict]:
    job = json.dumps({"limit_bytes": LIMIT_BYTES, "cases": argvs})
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(["nice", "-n", "10", sys.executable, str(CHILD)], input=job, cwd=ROOT,
                          capture_output=True, text=True, timeout=850, env=env)
    results = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    assert len(results) == len(argvs), f"the child stopped after {len(results)} cases: {proc.stderr[-2000:]}"
    return results


def test_mutated_input_files_give_exit_0_or_one_error_line(tmp_path: Path) -> None:
    cases = _cases(tmp_path)
    results = _run_child([argv for _, _, argv in cases])
    failures = []
    exits: dict[str, set[int | None]] = {kind: set() for kind in KINDS}
    for (label, what, argv), res in zip(cases, results, strict=True):
        exits[label.split(" #")[0]].add(res["code"])
        err_lines = [ln for ln in res["err"].splitlines() if ln.strip()]
        ok = res["escaped"] is None and (res["code"] == 0 or (
            res["code"] == 2 and len(err_lines) == 1 and ": error: " in err_lines[0]
            and "Traceback" not in res["err"]))
        if not ok:
            failures.append(f"{label}: {what}: {' '.join(argv[:2])} -> code {res['code']}, "
                            f"escaped {res['escaped']}, stderr {res['err'][-400:]!r}")
    assert not failures, f"{len(failures)} of {len(cases)} cases failed:\n" + "\n".join(failures[:20])
    # the generator is not vacuous: every kind but the rig (whose valid files stop at the missing bus) has
    # inputs that are still accepted, and refused ones
    for kind in ("fis_json", "fis_matlab", "system_toml", "measured_csv"):
        assert 0 in exits[kind] and 2 in exits[kind], (kind, exits[kind])
