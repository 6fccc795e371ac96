"""Private keys are created 0600 by the open call itself, never written with the umask's mode and chmod'ed later."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from core.errors import ConfigError
from runtime.deploy import pki


@pytest.fixture
def no_chmod(monkeypatch: pytest.MonkeyPatch):
    """Any chmod after the write is a no-op: what the file was created with is what stays."""
    monkeypatch.setattr(Path, "chmod", lambda self, mode: None)
    old = os.umask(0o022)
    yield
    os.umask(old)


def _mode(p: str | Path) -> int:
    return stat.S_IMODE(os.stat(p).st_mode)


def test_every_private_key_of_a_lab_pki_is_created_0600(tmp_path: Path, no_chmod) -> None:
    paths = pki.make_lab_pki(tmp_path / "pki", deployers=("alice",), monitors=("screen",))
    keys = [paths["ca_key"], paths["rig_key"], paths["deployers"]["alice"]["key"],
            paths["deployers"]["alice"]["signing_key"], paths["monitors"]["screen"]["key"]]
    assert [oct(_mode(k)) for k in keys] == [oct(0o600)] * len(keys)
    assert _mode(paths["ca"]) & 0o044  # certificates stay readable: only keys are private


def test_an_existing_key_file_is_never_reused(tmp_path: Path) -> None:
    target = tmp_path / "k.ed25519.key"
    target.write_text("someone else's file")
    os.chmod(target, 0o644)
    with pytest.raises(ConfigError, match="already exists"):
        pki.make_signing_key(tmp_path, "k")
    assert target.read_text() == "someone else's file"


def test_a_planted_symlink_is_not_followed(tmp_path: Path) -> None:
    elsewhere = tmp_path / "elsewhere"
    (tmp_path / "k.ed25519.key").symlink_to(elsewhere)
    with pytest.raises(ConfigError):
        pki.make_signing_key(tmp_path, "k")
    assert not elsewhere.exists()
