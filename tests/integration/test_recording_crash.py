"""A real ``quakeloop run`` killed with SIGKILL mid-run: its recording reads back up to the last batch written,
is never called complete, exports with its gaps marked, and is never overwritten by the next run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from core.errors import DataError
from runtime.recording import csv_sidecar, export, read_recording

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.timeout(400)


def _run(args: list[str], **kw: object) -> subprocess.Popen:
    cmd = [sys.executable, "-c", "import sys; from runtime.cli import dispatch; sys.exit(dispatch(sys.argv[1:]))",
           "run", "--rig", str(ROOT / "configs" / "rig.toml"), "--controller", "0.5", *args]
    return subprocess.Popen(cmd, cwd=ROOT, stdin=subprocess.DEVNULL, **kw)  # type: ignore[call-overload]


def test_kill_9_of_a_run_leaves_every_flushed_batch_and_no_claim_of_completeness(tmp_path: Path) -> None:
    rec_dir = tmp_path / "rec"
    proc = _run(["--duration", "40", "--record-dir", str(rec_dir), "--telemetry", "thread"],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    seen = 0
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            seen = read_recording(rec_dir).chunks
        except DataError:  # not created yet, or its schema not written yet
            seen = 0
        if seen >= 5:  # a second or so of the loop is on disk, in several batches
            break
        time.sleep(0.2)
    assert proc.poll() is None, "the run ended before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)
    rec = read_recording(rec_dir)
    assert rec.chunks >= seen >= 5 and rec.n_ticks > 0
    assert rec.summary is None and not rec.complete
    ticks = rec["tick"][:, 0]
    assert (ticks[1:] > ticks[:-1]).all()  # every batch intact and in order (real time may skip slots)
    out = export(rec, tmp_path / "crashed.csv")
    meta = json.loads(csv_sidecar(out).read_text())
    assert meta["complete"] is False and meta["run_id"] == rec.run_id
    assert 0 < meta["rows"] - meta["gap_rows"] <= rec.n_ticks  # recorded rows, and only those, carry data
    cli = subprocess.run([sys.executable, "-m", "runtime.recording", str(rec_dir), str(tmp_path / "c.mat"),
                          str(tmp_path / "c.parquet")], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert cli.returncode == 0 and cli.stdout.count("incomplete (no summary of this run") == 2, cli.stderr

    again = _run(["--duration", "1", "--record-dir", str(rec_dir)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                 text=True)
    _, err = again.communicate(timeout=300)
    assert again.returncode == 2 and "already holds a recording" in err and "Traceback" not in err
    assert read_recording(rec_dir).n_ticks == rec.n_ticks  # untouched
