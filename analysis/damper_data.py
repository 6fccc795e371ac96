"""Damper test data: one test = time, displacement, velocity, command voltage and measured force.

Internal units are the thesis's FIS inputs: displacement mm, velocity cm/s, voltage V, force N. The
force is the damper's *resisting* force in the load-cell convention (positive while the damper is
being extended, i.e. it grows with velocity, as in Spencer et al. 1997 and the thesis's figures); the
force on the floor above the damper is its negative (``fis.damper_model`` applies that sign).

Measured data arrive as CSV (``load_damper_csv``). Columns are found by name or given explicitly;
units come from the header (``disp_mm``, ``D (cm)``, ``force [kN]``) or from options. A column named
just ``V`` is the classic trap: the Dyke data use it for velocity next to a voltage column ``Y``, other
files use it for voltage. It is never taken as voltage unless said so, and a "voltage" column that
swings negative by more than a little is refused as being a velocity.
"""

from __future__ import annotations

import csv
import io
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.errors import DataError, UsageError
from core.textfile import MAX_CSV_BYTES, read_text

QUANTITIES = ("time", "disp", "vel", "volt", "force")

#: unit -> factor to the internal unit, per quantity
UNIT_FACTORS: dict[str, dict[str, float]] = {
    "time": {"s": 1.0, "ms": 1e-3},
    "disp": {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4},
    "vel": {"cm/s": 1.0, "mm/s": 0.1, "m/s": 100.0, "in/s": 2.54},
    "volt": {"v": 1.0, "mv": 1e-3},
    "force": {"n": 1.0, "kn": 1000.0, "lbf": 4.4482216152605, "kip": 4448.2216152605},
}

#: header names (lower case, unit stripped) recognised without --columns; 'v' is handled apart
ALIASES: dict[str, tuple[str, ...]] = {
    "time": ("t", "time", "time_s", "sec", "seconds"),
    "disp": ("d", "x", "disp", "displacement", "stroke"),
    "vel": ("vel", "velocity", "xdot"),
    "volt": ("y", "volt", "volts", "voltage", "cmd", "command", "u", "cmd_v"),
    "force": ("f", "force", "load"),
}

#: a voltage channel below this (V) is not a command voltage (MR drivers take 0..10 V)
MIN_PLAUSIBLE_VOLT = -0.5


@dataclass
class DamperTest:
    """One characterization test in the FIS's units (mm, cm/s, V, N resisting force)."""

    name: str
    t_s: np.ndarray
    disp_mm: np.ndarray
    vel_cms: np.ndarray
    cmd_V: np.ndarray
    force_N: np.ndarray

    @property
    def dt_s(self) -> float:
        return float(self.t_s[1] - self.t_s[0])

    @property
    def n(self) -> int:
        return int(self.t_s.shape[0])

    def inputs(self) -> np.ndarray:
        """(N, 3) FIS inputs: displacement mm, velocity cm/s, voltage V."""
        return np.column_stack([self.disp_mm, self.vel_cms, self.cmd_V])

    def window(self, t0_s: float, t1_s: float, name: str | None = None) -> DamperTest:
        """The samples with t0 <= t < t1 (used to split a record into fit and validation parts)."""
        keep = (self.t_s >= t0_s) & (self.t_s < t1_s)
        return DamperTest(name or self.name, self.t_s[keep], self.disp_mm[keep], self.vel_cms[keep],
                          self.cmd_V[keep], self.force_N[keep])


def velocity_backward_4th(x: np.ndarray, dt_s: float) -> np.ndarray:
    """Thesis eq. 9: v_i = (3x_{i-4} - 16x_{i-3} + 36x_{i-2} - 48x_{i-1} + 25x_i) / (12 dt).

    Backward (causal) like the lab's real-time estimate; the first four samples see x held at x_0
    before the record starts (the tests start at rest).
    """
    x = np.asarray(x, dtype=float)
    xp = np.concatenate([np.full(4, x[0]), x])
    return (3 * xp[:-4] - 16 * xp[1:-3] + 36 * xp[2:-2] - 48 * xp[3:-1] + 25 * xp[4:]) / (12.0 * dt_s)


def parse_mapping(text: str | None, what: str) -> dict[str, str]:
    """``"disp=cm,vel=cm/s"`` -> {"disp": "cm", "vel": "cm/s"}; keys must be known quantities."""
    if not text:
        return {}
    out: dict[str, str] = {}
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if "=" not in part:
            raise UsageError(f"--{what} {text!r}: {part!r} is not KEY=VALUE (e.g. disp=cm)")
        key, value = (s.strip() for s in part.split("=", 1))
        key = {"voltage": "volt", "velocity": "vel", "displacement": "disp", "t": "time"}.get(key, key)
        if key not in QUANTITIES:
            raise UsageError(f"--{what}: unknown key {key!r}; use {', '.join(QUANTITIES)}")
        out[key] = value
    return out


_UNIT_RE = re.compile(r"^(?P<name>.*?)\s*(?:[\(\[](?P<unit>[^\)\]]+)[\)\]])\s*$")


def _split_header(raw: str) -> tuple[str, str | None]:
    """'D (cm)' -> ('d', 'cm'); 'disp_mm' -> ('disp', 'mm'); 'F' -> ('f', None)."""
    h = raw.strip().strip('"').strip()
    m = _UNIT_RE.match(h)
    if m:
        return m.group("name").strip().lower(), m.group("unit").strip()
    low = h.lower()
    for q in ("disp", "vel", "force", "time", "volt"):
        for unit in UNIT_FACTORS[q]:
            suffix = "_" + unit.replace("/", "")
            if low.endswith(suffix) and len(low) > len(suffix):
                return low[: -len(suffix)], unit
    return low, None


def _find_columns(names: list[str], explicit: dict[str, str]) -> dict[str, int]:
    """Map quantities to column indices: explicit names first, then aliases; 'V' never becomes voltage."""
    lowered = [n.lower() for n in names]
    found: dict[str, int] = {}
    for q, col in explicit.items():
        key = col.strip().lower()
        if key not in lowered:
            raise DataError(f"--columns {q}={col}: no column {col!r} in the CSV; columns are {names}")
        found[q] = lowered.index(key)
    for q in QUANTITIES:
        if q in found:
            continue
        for alias in ALIASES[q]:
            if alias in lowered and lowered.index(alias) not in found.values():
                found[q] = lowered.index(alias)
                break
    if "v" in lowered and lowered.index("v") not in found.values():
        if "volt" in found and "vel" not in found:
            found["vel"] = lowered.index("v")  # a separate voltage column exists: V is the velocity
        elif "volt" not in found:
            raise DataError("column 'V' is ambiguous (velocity or voltage?) and no other voltage column was "
                            "found; say which with --columns volt=V (or vel=V plus volt=<column>)")
    for q in ("time", "disp", "volt", "force"):
        if q not in found:
            raise DataError(f"no {q} column in the CSV (columns {names}); name it with --columns {q}=<column>")
    return found


def _read_rows(path: Path) -> tuple[list[str], list[list[str]]]:
    try:
        text = read_text(path, "damper data file", DataError, MAX_CSV_BYTES)
        rows = [r for r in csv.reader(io.StringIO(text, newline="")) if r and any(cell.strip() for cell in r)]
    except FileNotFoundError:
        raise DataError(f"damper data file {path} not found") from None
    except UnicodeDecodeError:
        raise DataError(f"{path}: not a text CSV file") from None
    if len(rows) < 10:
        raise DataError(f"{path}: {len(rows)} rows; a damper test needs a header and many samples")
    return [h.strip().strip('"') for h in rows[0]], rows[1:]


def _column(rows: list[list[str]], idx: int, label: str, path: Path) -> np.ndarray:
    out = np.empty(len(rows))
    for k, row in enumerate(rows):
        cell = row[idx].strip() if idx < len(row) else ""
        try:
            out[k] = float(cell)
        except ValueError:
            raise DataError(f"{path}: row {k + 2}, column {label!r}: {cell!r} is not a number; "
                            "fix or delete that row") from None
        if not math.isfinite(out[k]):
            raise DataError(f"{path}: row {k + 2}, column {label!r} is {cell!r} (NaN/inf); "
                            "fix or delete that row")
    return out


def _unit_factor(q: str, header_unit: str | None, given: dict[str, str], label: str) -> float:
    unit = given.get(q, header_unit)
    defaults = {"time": "s", "volt": "V"}
    if unit is None:
        unit = defaults.get(q)
    if unit is None:
        choices = "|".join(UNIT_FACTORS[q])
        raise DataError(f"unit of the {q} column {label!r} is unknown; give it with --units {q}={choices} "
                        f"or put it in the header (e.g. {label} ({list(UNIT_FACTORS[q])[0]}))")
    factors = UNIT_FACTORS[q]
    key = unit.strip().lower()
    if key not in factors:
        raise DataError(f"{q} unit {unit!r} (column {label!r}) is not supported; use one of {', '.join(factors)}")
    return factors[key]


def _check_uniform(t: np.ndarray, path: Path) -> float:
    """The sampling step; refuse gaps or jitter beyond 0.3 sample from a uniform grid.

    The grid is checked, not each difference: time columns printed with few digits (the Dyke file
    has 0.1 ms resolution at 0.33 ms steps) have uneven differences but sit on a uniform grid.
    """
    if np.any(np.diff(t) <= 0):
        k = int(np.nonzero(np.diff(t) <= 0)[0][0])
        raise DataError(f"{path}: time does not increase at row {k + 3}; sort the rows or check the time column")
    n = t.shape[0]
    step = float(t[-1] - t[0]) / (n - 1)
    resid = t - (t[0] + step * np.arange(n))
    bad = np.nonzero(np.abs(resid) > 0.3 * step)[0]
    if bad.size:
        k = int(bad[0])
        raise DataError(f"{path}: time is not uniformly sampled (row {k + 2}: t={t[k]:.6g} s is "
                        f"{resid[k] / step:+.2f} steps off a uniform {step:.6g} s grid); resample it to a "
                        "constant step first")
    return step


def load_damper_csv(path: str | Path, columns: str | dict[str, str] | None = None,
                    units: str | dict[str, str] | None = None, velocity: str = "derive") -> DamperTest:
    """Read a measured damper test; ``velocity='derive'`` uses eq. 9 on displacement, 'column' the file's."""
    path = Path(path)
    explicit = parse_mapping(columns, "columns") if isinstance(columns, str) or columns is None else columns
    given = parse_mapping(units, "units") if isinstance(units, str) or units is None else units
    if velocity not in ("derive", "column"):
        raise UsageError(f"velocity={velocity!r}: use 'derive' (thesis eq. 9) or 'column'")
    header, rows = _read_rows(path)
    split = [_split_header(h) for h in header]
    found = _find_columns([s[0] for s in split], explicit)
    data: dict[str, np.ndarray] = {}
    for q, idx in found.items():
        if q == "vel" and velocity == "derive":
            continue
        raw = _column(rows, idx, header[idx], path)
        data[q] = raw * _unit_factor(q, split[idx][1], given, header[idx])
    if float(np.min(data["volt"])) < MIN_PLAUSIBLE_VOLT:
        label = header[found["volt"]]
        raise DataError(f"column {label!r} taken as voltage goes down to {np.min(data['volt']):.3g} V: that is a "
                        "velocity, not a command voltage; pick the voltage column with --columns volt=<column>")
    dt = _check_uniform(data["time"], path)
    if velocity == "column":
        if "vel" not in data:
            raise DataError(f"{path}: --velocity column but no velocity column; name it with --columns vel=<column>")
        vel = data["vel"]
    else:
        vel = velocity_backward_4th(data["disp"], dt) / 10.0  # mm/s -> cm/s
    t = dt * np.arange(data["time"].shape[0])
    return DamperTest(path.stem, t, data["disp"], vel, data["volt"], data["force"])


def resample(test: DamperTest, factor: int) -> DamperTest:
    """Keep every ``factor``-th sample after a moving average over ``factor`` samples (anti-alias)."""
    if factor <= 1:
        return test
    kernel = np.ones(factor) / factor

    def smooth(x: np.ndarray) -> np.ndarray:
        return np.convolve(x, kernel, mode="full")[: x.shape[0]][::factor]

    disp = smooth(test.disp_mm)
    t = test.t_s[::factor]
    return DamperTest(test.name, t - t[0], disp, velocity_backward_4th(disp, float(t[1] - t[0])) / 10.0,
                      smooth(test.cmd_V), smooth(test.force_N))
