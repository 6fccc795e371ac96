"""Reading a user's text file safely: a size limit before reading, UTF-8 checked, one-line errors.

Every reader of a file a user names (FIS, TOML configs, measured CSV, DBC) goes through here, so a
directory, an unreadable path, a 2 GB file or a Latin-1 file gives a message naming the file and the
fix instead of a traceback or an out-of-memory kill. The limits are far above any real file of the
kind (the largest shipped config is a few kB, a 10-minute 1 kHz measured CSV is ~60 MB).
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path

from core.errors import ConfigError, QuakeloopError

#: upper bounds (bytes) per kind of file; a file above them is refused before a byte is read
MAX_CONFIG_BYTES = 1 << 20        # TOML configs (rig, system, structure, damper)
MAX_FIS_BYTES = 8 << 20           # FIS JSON / MATLAB .fis (a 10k-rule FIS is ~0.6 MB)
MAX_DBC_BYTES = 4 << 20
MAX_CSV_BYTES = 256 << 20         # measured-data and damper-test CSVs


def short(value: object, limit: int = 60) -> str:
    """``repr`` of a piece of user input, cut so an error message stays one short line."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + f"... ({len(text)} characters)"


def check_readable(path: str | Path, what: str, error: type[QuakeloopError] = ConfigError,
                   max_bytes: int = MAX_CONFIG_BYTES) -> Path:
    """The path as a Path once it is known to be a readable regular file no larger than ``max_bytes``."""
    p = Path(path)
    if not p.exists():
        raise error(f"{what} {p}: cannot read (no such file); check the path")
    if p.is_dir():
        raise error(f"{what} {p}: cannot read (is a directory); give a file")
    if not p.is_file():
        raise error(f"{what} {p}: not a regular file; give a file")
    if not os.access(p, os.R_OK):
        raise error(f"{what} {p}: cannot read (permission denied); make it readable (chmod u+r)")
    size = p.stat().st_size
    if size > max_bytes:
        raise error(f"{what} {p}: {size / 1e6:.1f} MB is larger than the {max_bytes / 1e6:.0f} MB limit for "
                    "this kind of file; is it the right file?")
    return p


def read_bytes(path: str | Path, what: str, error: type[QuakeloopError] = ConfigError,
               max_bytes: int = MAX_CONFIG_BYTES) -> bytes:
    """The file's bytes, at most ``max_bytes`` of them (also if it grows while read)."""
    p = check_readable(path, what, error, max_bytes)
    try:
        with p.open("rb") as fh:
            data = fh.read(max_bytes + 1)
    except OSError as exc:
        raise error(f"{what} {p}: cannot read ({exc.strerror}); check the path") from None
    if len(data) > max_bytes:
        raise error(f"{what} {p}: larger than the {max_bytes / 1e6:.0f} MB limit for this kind of file")
    return data


def read_text(path: str | Path, what: str, error: type[QuakeloopError] = ConfigError,
              max_bytes: int = MAX_CONFIG_BYTES) -> str:
    """The file as UTF-8 text; a byte that is not UTF-8 is named with its offset."""
    data = read_bytes(path, what, error, max_bytes)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise error(f"{what} {path}: not UTF-8 text (byte {data[exc.start]:#04x} on line {line}); "
                    "save the file as UTF-8") from None


def read_toml(path: str | Path, what: str, error: type[QuakeloopError] = ConfigError) -> dict:
    """The file parsed as TOML, after ``read_text``'s checks; a syntax error names the file and TOML's line."""
    text = read_text(path, what, error)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{what} {path}: not valid TOML ({exc}); fix that line") from None
