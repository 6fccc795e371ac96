"""Ground-motion records from a user's files: PEER NGA ``.AT2``, time/acceleration text or CSV, one column.

Each reader returns a ``RawRecord`` (samples in the file's own unit, the step, the unit and where the unit
came from). ``read_record_file`` picks the reader from the file; ``to_mps2`` converts and refuses a unit
the record's peak makes implausible, because a record in gal read as g (or the reverse) is the mistake a
lab makes most and it would silently scale a test by 100 or 980.

Formats:

- PEER NGA ``.AT2``: four header lines (the third names the unit, e.g. ``UNITS OF G``; the fourth gives
  ``NPTS=`` and ``DT=``), then the values, any number a row.
- A measured-data CSV (the project's contract): a header row with ``time_s`` and ``ground_accel_mps2``
  among its columns; a recorded shake-table motion replays from it.
- Two columns (time in s, acceleration), separated by commas, semicolons, tabs or spaces; an optional
  header row of names and ``#`` / ``%`` comment lines, either of which may name the unit.
- One column of accelerations: the step comes from ``record_dt_s`` (``--record-dt-s``).

The unit comes from ``units`` (``--record-units``), else from the header; with neither it is assumed to
be g and the record carries a warning that says so.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.errors import DataError, UsageError

G_MPS2 = 9.80665
#: what one unit of each accepted unit is in m/s^2
UNIT_MPS2 = {"g": G_MPS2, "mps2": 1.0, "gal": 0.01}
UNITS = tuple(UNIT_MPS2)
#: the unit a header-less file is read in (with a warning): accelerograms are most often given in g
ASSUMED_UNIT = "g"
#: peak ground accelerations outside this range (gal) mean the unit is wrong, not that the quake is odd:
#: below 1 gal nothing a structure test cares about happens, above 5 g no recorded motion has gone
PLAUSIBLE_PGA_GAL = (1.0, 5.0 * G_MPS2 * 100.0)
#: relative deviation of any time step from the mean step above which a time column is refused
MAX_STEP_DEVIATION = 0.01
#: files larger than this are refused before reading (a 600 s record at 1 kHz in text is ~15 MB)
MAX_FILE_BYTES = 64 * 1024 * 1024

_COMMENT_PREFIXES = ("#", "%", "!")
_UNIT_PATTERNS: tuple[tuple[str, re.Pattern[str]], ...] = (
    ("gal", re.compile(r"cm\s*/\s*s(ec)?(\s*\^?\s*2|\s*/\s*s(ec)?|\*\*2|2)|\bgals?\b|_gal\b", re.I)),
    ("mps2", re.compile(r"\bm\s*/\s*s(ec)?(\s*\^?\s*2|\s*/\s*s(ec)?|\*\*2|2)|\bmps2\b|_mps2\b", re.I)),
    ("g", re.compile(r"\bunits?\s*(?:of|in|are|is|:|=)?\s*[(\[]?\s*g\b|\(g\)|\[g\]|\bin\s+g\b|_g\b", re.I)),
)


@dataclass(frozen=True)
class RawRecord:
    """A record as the file gives it: samples in ``unit``, on the uniform step ``dt_s``."""

    path: Path
    file_format: str          # "peer-at2", "measured-csv", "two-column", "one-column"
    dt_s: float
    values: np.ndarray
    unit: str | None          # None: the file does not say
    unit_source: str          # "header", "column name", "--record-units", ""


def unit_from_text(text: str) -> str | None:
    """The unit a header names (``cm/s^2`` -> gal, ``m/s^2`` -> mps2, ``units of g`` -> g), else None."""
    for unit, pattern in _UNIT_PATTERNS:
        if pattern.search(text):
            return unit
    return None


def check_units(units: str | None) -> str | None:
    """``units`` as one of UNITS (``m/s^2`` and ``cm/s^2`` accepted as spellings), or a UsageError."""
    if units is None:
        return None
    key = units.strip().lower()
    key = {"m/s^2": "mps2", "m/s2": "mps2", "cm/s^2": "gal", "cm/s2": "gal"}.get(key, key)
    if key not in UNIT_MPS2:
        raise UsageError(f"--record-units {units!r}: choose one of {', '.join(UNITS)}")
    return key


def _read_text(path: Path) -> str:
    if not path.is_file():
        raise DataError(f"record file {path}: not a readable file; give a record name or a path to a file")
    size = path.stat().st_size
    if size > MAX_FILE_BYTES:
        raise DataError(f"record file {path}: {size / 1e6:.0f} MB is more than {MAX_FILE_BYTES / 1e6:.0f} MB; "
                        "cut it to the motion you want to play")
    try:
        return path.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise DataError(f"record file {path}: not UTF-8 text (byte {exc.start}); save it as plain text") from None


def _float(token: str, path: Path, line_no: int) -> float:
    """A number (Fortran ``1.0D-3`` too); an empty field is NaN, refused later if the column is used."""
    if not token:
        return math.nan
    try:
        return float(token.replace("D", "E").replace("d", "e"))
    except ValueError:
        raise DataError(f"record file {path}, line {line_no}: {token!r} is not a number") from None


def _finite(values: np.ndarray, line_nos: list[int], path: Path, what: str) -> np.ndarray:
    bad = np.flatnonzero(~np.isfinite(values))
    if len(bad):
        raise DataError(f"record file {path}, line {line_nos[bad[0]]}: {what} is {float(values[bad[0]])} "
                        f"({len(bad)} such rows); fill or cut the gap")
    return values


def _check_dt(dt_s: float, path: Path, where: str) -> float:
    if not math.isfinite(dt_s) or dt_s <= 0:
        raise DataError(f"record file {path}: {where} {dt_s:g} s is not a positive time step")
    return dt_s


def read_peer_at2(path: Path, text: str | None = None) -> RawRecord:
    """A PEER NGA ``.AT2`` file: header lines 1-4 (unit on line 3, ``NPTS=``/``DT=`` on line 4), values."""
    lines = (_read_text(path) if text is None else text).splitlines()
    if len(lines) < 5:
        raise DataError(f"record file {path}: a PEER .AT2 file has 4 header lines and then values; "
                        f"this one has {len(lines)} lines")
    npts_m = re.search(r"NPTS\s*=\s*(\d+)", lines[3], re.I)
    dt_m = re.search(r"DT\s*=\s*([0-9.eE+-]+)", lines[3], re.I)
    if npts_m is None or dt_m is None:
        # the older NGA layout: "4000    0.0100    NPTS, DT"
        old = re.match(r"\s*(\d+)\s+([0-9.eE+-]+)\s+NPTS\s*,\s*DT", lines[3], re.I)
        if old is None:
            raise DataError(f"record file {path}, line 4: no 'NPTS=' and 'DT=' (PEER .AT2 header); "
                            "check the file is a PEER NGA acceleration file")
        npts, dt_text = int(old.group(1)), old.group(2)
    else:
        npts, dt_text = int(npts_m.group(1)), dt_m.group(1)
    dt_s = _check_dt(_float(dt_text, path, 4), path, "DT=")
    pairs = [(_float(tok, path, i + 1), i + 1) for i, line in enumerate(lines[4:], start=4) for tok in line.split()]
    if len(pairs) != npts:
        raise DataError(f"record file {path}: the header says NPTS={npts} but the file has {len(pairs)} values")
    values = _finite(np.array([v for v, _ in pairs]), [n for _, n in pairs], path, "an acceleration")
    unit = unit_from_text(lines[2]) or unit_from_text(" ".join(lines[:3]))
    return RawRecord(path, "peer-at2", dt_s, values, unit, "header" if unit else "")


def _split(line: str) -> list[str]:
    """Fields of a row: comma- or semicolon-separated (empty fields kept), else whitespace-separated."""
    for sep in (",", ";"):
        if sep in line:
            return [tok.strip() for tok in line.split(sep)]
    return line.split()


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _uniform_dt(time_s: np.ndarray, path: Path) -> float:
    if len(time_s) < 2:
        raise DataError(f"record file {path}: {len(time_s)} sample(s); a record needs at least two")
    steps = np.diff(time_s)
    dt_s = float((time_s[-1] - time_s[0]) / (len(time_s) - 1))
    _check_dt(dt_s, path, "the time column's step")
    worst = int(np.argmax(np.abs(steps - dt_s)))
    if abs(steps[worst] - dt_s) > MAX_STEP_DEVIATION * dt_s:
        raise DataError(f"record file {path}: the time column is not uniform (step {steps[worst]:g} s after "
                        f"t = {time_s[worst]:g} s, mean {dt_s:g} s); resample it to a uniform step")
    return dt_s


@dataclass
class _Table:
    comments: list[str]
    header: list[str]
    data: np.ndarray          # (rows, columns), NaN where a field is empty or NaN
    line_nos: list[int]       # the file's line number of each row


def _table(path: Path, text: str) -> _Table:
    """Comment lines, the header row's names (or []) and the rows of a delimited text file."""
    table = _Table([], [], np.empty((0, 0)), [])
    rows: list[list[float]] = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith(_COMMENT_PREFIXES):
            table.comments.append(stripped.lstrip("#%! "))
            continue
        tokens = _split(stripped)
        if not rows and not table.header and not all(_is_number(t) for t in tokens if t):
            table.header = tokens
            continue
        row = [_float(t, path, line_no) for t in tokens]
        if rows and len(row) != len(rows[0]):
            raise DataError(f"record file {path}, line {line_no}: {len(row)} values where the rows above have "
                            f"{len(rows[0])}; every row needs the same columns")
        rows.append(row)
        table.line_nos.append(line_no)
    if not rows:
        raise DataError(f"record file {path}: no rows of numbers found")
    table.data = np.array(rows)
    return table


def _measured_csv(path: Path, table: _Table) -> RawRecord:
    header = table.header
    if "time_s" not in header:
        raise DataError(f"record file {path}: a measured-data CSV with 'ground_accel_mps2' needs a 'time_s' column")
    if table.data.shape[1] != len(header):
        raise DataError(f"record file {path}: {table.data.shape[1]} values a row but {len(header)} column names")
    time_s = _finite(table.data[:, header.index("time_s")], table.line_nos, path, "time_s")
    accel = _finite(table.data[:, header.index("ground_accel_mps2")], table.line_nos, path, "ground_accel_mps2")
    return RawRecord(path, "measured-csv", _uniform_dt(time_s, path), accel, "mps2", "column name")


def read_text_record(path: Path, record_dt_s: float | None = None, text: str | None = None) -> RawRecord:
    """A delimited text file: a measured-data CSV, two columns (time s, acceleration) or one column."""
    table = _table(path, _read_text(path) if text is None else text)
    if "ground_accel_mps2" in table.header:
        return _measured_csv(path, table)
    named = unit_from_text(" ".join(table.header)) if table.header else None
    unit = named or unit_from_text(" ".join(table.comments))
    source = ("column name" if named else "header") if unit else ""
    data = table.data
    if data.shape[1] == 1:
        if record_dt_s is None:
            raise UsageError(f"record file {path}: one column of accelerations and no time; "
                             "give the step with --record-dt-s SECONDS")
        dt_s = _check_dt(float(record_dt_s), path, "--record-dt-s")
        accel = _finite(data[:, 0], table.line_nos, path, "an acceleration")
        return RawRecord(path, "one-column", dt_s, accel, unit, source)
    if data.shape[1] != 2:
        raise DataError(f"record file {path}: {data.shape[1]} columns; expected time (s) and acceleration, "
                        "one column of accelerations, or a measured-data CSV with 'ground_accel_mps2'")
    time_s = _finite(data[:, 0], table.line_nos, path, "the time")
    accel = _finite(data[:, 1], table.line_nos, path, "an acceleration")
    if np.any(np.diff(time_s) <= 0):
        raise DataError(f"record file {path}: the first column is not increasing, so it is not time in s; "
                        "two columns must be time (s) and acceleration")
    dt_s = _uniform_dt(time_s, path)
    if record_dt_s is not None and abs(float(record_dt_s) - dt_s) > MAX_STEP_DEVIATION * dt_s:
        raise UsageError(f"record file {path}: --record-dt-s {record_dt_s:g} disagrees with the time column's "
                         f"step {dt_s:g} s; drop --record-dt-s")
    return RawRecord(path, "two-column", dt_s, accel, unit, source)


def read_record_file(path: Path, units: str | None = None, record_dt_s: float | None = None) -> RawRecord:
    """The record in ``path`` in its own unit; ``units`` (one of UNITS) overrides what the file says."""
    path = Path(path)
    text = _read_text(path)
    first = text.lstrip().splitlines()[0] if text.strip() else ""
    if path.suffix.lower() == ".at2" or first.upper().startswith("PEER"):
        raw = read_peer_at2(path, text)
    else:
        raw = read_text_record(path, record_dt_s, text)
    units = check_units(units)
    if units is not None and raw.file_format == "measured-csv" and units != "mps2":
        raise UsageError(f"record file {path}: the column 'ground_accel_mps2' is in m/s^2; drop --record-units")
    if units is not None:
        raw = RawRecord(raw.path, raw.file_format, raw.dt_s, raw.values, units, "--record-units")
    return raw


def to_mps2(raw: RawRecord) -> tuple[np.ndarray, list[str]]:
    """The samples in m/s^2 and the warnings about their unit; a DataError when the peak is implausible."""
    unit = raw.unit or ASSUMED_UNIT
    accel_mps2 = raw.values * UNIT_MPS2[unit]
    pga_gal = float(np.max(np.abs(accel_mps2))) * 100.0 if len(accel_mps2) else 0.0
    warnings = []
    if raw.unit is None:
        warnings.append(f"record file {raw.path}: no unit in the file; assuming {ASSUMED_UNIT} (PGA {pga_gal:.4g} "
                        f"gal); say so with --record-units {'|'.join(UNITS)}")
    lo, hi = PLAUSIBLE_PGA_GAL
    if not lo <= pga_gal <= hi:
        peak = float(np.max(np.abs(raw.values)))
        fits = [u for u in UNITS if lo <= peak * UNIT_MPS2[u] * 100.0 <= hi]
        hint = f"it reads as a plausible motion in {' or '.join(fits)}" if fits else "no unit makes it plausible"
        raise DataError(f"record file {raw.path}: peak {peak:.4g} in {unit} ({raw.unit_source or 'assumed'}) is "
                        f"{pga_gal:.4g} gal, outside {lo:g}-{hi:g} gal, so the unit is wrong; {hint} "
                        f"(--record-units {'|'.join(UNITS)})")
    return accel_mps2, warnings
