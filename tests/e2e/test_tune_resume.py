"""A design run killed mid-way (SIGKILL of the real process) and resumed ends on the same final front."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from analysis.design import checkpoint

ROOT = Path(__file__).resolve().parents[2]
QUAKELOOP = ROOT / ".venv" / "bin" / "quakeloop"
DESIGN = ["tune", "--config", "miso", "--engine", "serial", "--pop", "8", "--gen", "60", "--seed", "5",
          "--duration-s", "10", "--ga-dt-s", "0.005", "--no-validate", "--json"]


def _tune(*extra: str) -> subprocess.Popen:
    return subprocess.Popen([str(QUAKELOOP), *DESIGN, *extra], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _generation(path: Path) -> int:
    try:
        return int(checkpoint.load_meta(path)["generation"])
    except Exception:  # noqa: BLE001 - not written yet (or mid-rename): keep polling
        return -1


@pytest.mark.slow
def test_killed_design_resumes_to_the_uninterrupted_front(tmp_path: Path) -> None:
    ck = tmp_path / "run.ck.npz"
    victim = _tune("--checkpoint", str(ck), "--out", str(tmp_path / "killed.fis.json"))
    deadline = time.monotonic() + 240
    while _generation(ck) < 10 and victim.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    victim.send_signal(signal.SIGKILL)
    victim.wait(timeout=30)
    assert victim.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    killed_at = _generation(ck)
    assert 10 <= killed_at < 61

    resumed = _tune("--resume", str(ck), "--checkpoint", str(ck), "--out", str(tmp_path / "resumed.fis.json"))
    whole = _tune("--out", str(tmp_path / "whole.fis.json"))
    out_r, err_r = resumed.communicate(timeout=300)
    out_w, err_w = whole.communicate(timeout=300)
    assert resumed.returncode == 0, err_r
    assert whole.returncode == 0, err_w
    r, w = json.loads(out_r), json.loads(out_w)
    assert np.array_equal(np.array(r["pareto_J"]), np.array(w["pareto_J"]))
    assert r["chosen"]["J_ga"] == w["chosen"]["J_ga"]
    fis_r, fis_w = (json.loads((tmp_path / f"{n}.fis.json").read_text()) for n in ("resumed", "whole"))
    fis_r.pop("name"), fis_w.pop("name")  # named after the file
    assert fis_r == fis_w
    assert _generation(ck) == 61


def test_resume_refuses_a_checkpoint_of_another_run(tmp_path: Path) -> None:
    ck = tmp_path / "small.npz"
    first = subprocess.run([str(QUAKELOOP), *DESIGN[:8], "2", "--seed", "5", "--duration-s", "1", "--ga-dt-s",
                            "0.005", "--no-validate", "--json", "--checkpoint", str(ck),
                            "--out", str(tmp_path / "a.fis.json")], cwd=ROOT, capture_output=True, text=True)
    assert first.returncode == 0, first.stderr
    other = subprocess.run([str(QUAKELOOP), *DESIGN[:8], "2", "--seed", "6", "--duration-s", "1", "--ga-dt-s",
                            "0.005", "--no-validate", "--json", "--no-progress", "--resume", str(ck),
                            "--out", str(tmp_path / "b.fis.json")], cwd=ROOT, capture_output=True, text=True)
    assert other.returncode == 2
    assert "seed" in other.stderr and len(other.stderr.strip().splitlines()) == 1
