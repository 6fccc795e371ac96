"""Loading the DBC (the wire format's definition) once per process, with errors that name the file."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import cantools

from core.errors import ConfigError
from core.paths import config_path
from core.textfile import MAX_DBC_BYTES, check_readable

DEFAULT_DBC = config_path("quakeloop.dbc")


@lru_cache(maxsize=8)
def _load(path: Path) -> cantools.database.can.Database:
    if not path.exists():
        raise ConfigError(f"DBC file {path} not found; the rig config's `dbc` key names it (default quakeloop.dbc)")
    check_readable(path, "DBC file", ConfigError, MAX_DBC_BYTES)  # a directory, unreadable or huge: one line
    try:
        db = cantools.database.load_file(str(path), database_format="dbc", strict=True)
    except (cantools.database.UnsupportedDatabaseFormatError, ValueError) as exc:
        raise ConfigError(f"{path}: not a valid DBC file ({exc})") from None
    if not isinstance(db, cantools.database.can.Database):  # a diagnostics (CDD) database: not what format=dbc gives
        raise ConfigError(f"{path}: not a CAN DBC database; the rig config's `dbc` key must name a .dbc file")
    return db


def load_dbc(path: str | Path = DEFAULT_DBC) -> cantools.database.can.Database:
    """The parsed DBC (cached: the rig loader and the codec both read it)."""
    return _load(Path(path).resolve())
