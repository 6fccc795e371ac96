"""The rig's child processes import only quakeloop's own installed code, never a package planted in the cwd.

A ``runtime/__init__.py`` in the directory the runtime is started from writes a marker file when it is
imported; the verifier and telemetry children are started from there and must leave no marker (and still
work: the verifier answers, the telemetry child opens its sinks).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from runtime.deploy.validation import RigFacts
from runtime.deploy.verifier import VerifierProcess
from runtime.hil_loop import record_schema
from runtime.telemetry_process import SinkConfig, TelemetryProcess

pytestmark = pytest.mark.timeout(240)


@pytest.fixture
def planted(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A cwd with a trojan ``runtime`` package; returns the marker path it would write."""
    marker = tmp_path / "PLANTED_CODE_RAN"
    (tmp_path / "runtime").mkdir()
    (tmp_path / "runtime" / "__init__.py").write_text(f"open({str(marker)!r}, 'w').write('ran')\n")
    monkeypatch.chdir(tmp_path)
    return marker


def test_the_plain_module_start_would_run_the_planted_code(planted: Path) -> None:
    """The attack is real in this directory: ``python -m runtime...`` imports the planted package."""
    subprocess.run([sys.executable, "-m", "runtime.deploy.verifier"], input=b"", capture_output=True, timeout=60,
                   check=False)
    assert planted.exists()


def test_verifier_child_ignores_a_planted_runtime_package(planted: Path, tmp_path: Path) -> None:
    from runtime.deploy.pki import make_signing_key

    _, pub = make_signing_key(tmp_path, "k")
    verifier = VerifierProcess(RigFacts("testrig"), [pub])  # the ping round trip: the child runs our code
    verifier.close()
    assert not planted.exists()


def test_telemetry_child_ignores_a_planted_runtime_package(planted: Path, tmp_path: Path) -> None:
    proc = TelemetryProcess(record_schema(3, 1, 4), 1024, SinkConfig(record_dir=str(tmp_path / "rec")))
    try:
        proc.start()
    finally:
        proc.stop()
    assert not planted.exists()
