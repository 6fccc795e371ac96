"""The measured-data contract: one CSV per run, the format recordings export and ``diagnose`` reads.

A header row, then one row per sample at a uniform step; lines starting with ``#`` are comments.
Required columns: ``time_s``, ``ground_accel_mps2``, ``accel_1_mps2`` .. ``accel_3_mps2`` (absolute
floor accelerations, what accelerometers measure). Optional: ``disp_1_m`` .. ``disp_3_m`` (floor
displacement relative to the ground) and, per damper X (A, B), ``damper_X_force_N`` (load cell: the
force the damper applies to the floor above its story, +x; the floor below takes the reaction) and
``damper_X_cmd_V`` (the command *sent* at that tick; the system's ``command_delay_ticks`` says when it
acts). Loading checks what a lab gets wrong (missing columns, jittery or backwards time, NaN gaps,
accelerations in g or gal, displacements in mm) and either fails with a DataError that names the
column and the fix, or repairs short gaps and records a warning.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.errors import DataError
from core.textfile import MAX_CSV_BYTES, read_text

G_MPS2 = 9.80665
N_FLOORS_DEFAULT = 3
#: longest NaN run (samples) that is interpolated with a warning instead of an error
MAX_GAP_SAMPLES = 5
#: relative jitter of the time step above which the data are refused (resample them first)
MAX_STEP_JITTER = 1e-3
#: with resampling, a single step up to this many median steps is interpolated over; a longer one is a gap
MAX_RESAMPLE_STEP = 2.5
#: a sample step longer than this (10 Hz) is time in ms/us/ns, not s: the tools need >= 100 Hz data
MAX_STEP_S = 0.1
#: every acceleration below this peak (m/s^2) means the columns are in g (a record in m/s^2 this weak
#: carries no usable excitation either)
G_SUSPECT_PEAK_MPS2 = 0.2

_ACCEL_RE = re.compile(r"^accel_(\d+)_mps2$")
_DISP_RE = re.compile(r"^disp_(\d+)_m$")
_FORCE_RE = re.compile(r"^damper_([A-Za-z0-9]+)_force_N$")
_CMD_RE = re.compile(r"^damper_([A-Za-z0-9]+)_cmd_V$")


@dataclass
class MeasuredData:
    """One run's measured channels on a uniform step (arrays share the first axis: samples)."""

    time_s: np.ndarray
    ground_accel_mps2: np.ndarray
    accel_mps2: np.ndarray                      # (N, n_floors)
    disp_m: np.ndarray | None = None            # (N, n_floors) or None
    force_N: dict[str, np.ndarray] = field(default_factory=dict)
    cmd_V: dict[str, np.ndarray] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    comments: list[str] = field(default_factory=list)
    source: str = ""

    @property
    def n_samples(self) -> int:
        return len(self.time_s)

    @property
    def n_floors(self) -> int:
        return self.accel_mps2.shape[1]

    @property
    def dt_s(self) -> float:
        return float((self.time_s[-1] - self.time_s[0]) / (len(self.time_s) - 1))

    @property
    def damper_names(self) -> tuple[str, ...]:
        return tuple(sorted(set(self.force_N) | set(self.cmd_V)))

    def columns(self) -> dict[str, np.ndarray]:
        """Every channel by its CSV column name, in the contract's order."""
        cols = {"time_s": self.time_s, "ground_accel_mps2": self.ground_accel_mps2}
        for j in range(self.n_floors):
            cols[f"accel_{j + 1}_mps2"] = self.accel_mps2[:, j]
        if self.disp_m is not None:
            for j in range(self.n_floors):
                cols[f"disp_{j + 1}_m"] = self.disp_m[:, j]
        for name in self.damper_names:
            if name in self.force_N:
                cols[f"damper_{name}_force_N"] = self.force_N[name]
            if name in self.cmd_V:
                cols[f"damper_{name}_cmd_V"] = self.cmd_V[name]
        return cols

    def column(self, name: str) -> np.ndarray:
        cols = self.columns()
        if name not in cols:
            raise DataError(f"column {name!r} is not in the data; present: {', '.join(cols)}")
        return cols[name]

    def segment(self, i0: int, i1: int) -> MeasuredData:
        """Samples i0..i1-1 (time kept as recorded)."""
        return MeasuredData(self.time_s[i0:i1], self.ground_accel_mps2[i0:i1], self.accel_mps2[i0:i1],
                            None if self.disp_m is None else self.disp_m[i0:i1],
                            {k: v[i0:i1] for k, v in self.force_N.items()},
                            {k: v[i0:i1] for k, v in self.cmd_V.items()},
                            list(self.warnings), list(self.comments), self.source)


def from_columns(cols: dict[str, np.ndarray], warnings: list[str] | None = None,
                 comments: list[str] | None = None, source: str = "") -> MeasuredData:
    """Build MeasuredData from named columns (names as in the CSV contract); no validation."""
    floors = sorted(int(m.group(1)) for c in cols if (m := _ACCEL_RE.match(c)))
    accel = np.column_stack([cols[f"accel_{j}_mps2"] for j in floors])
    disp_floors = [j for j in floors if f"disp_{j}_m" in cols]
    disp = np.column_stack([cols[f"disp_{j}_m"] for j in floors]) if disp_floors == floors else None
    force = {m.group(1): np.asarray(v, float) for c, v in cols.items() if (m := _FORCE_RE.match(c))}
    cmd = {m.group(1): np.asarray(v, float) for c, v in cols.items() if (m := _CMD_RE.match(c))}
    return MeasuredData(np.asarray(cols["time_s"], float), np.asarray(cols["ground_accel_mps2"], float),
                        accel, disp, force, cmd, warnings or [], comments or [], source)


def write_measured_csv(path: str | Path, data: MeasuredData, comments: list[str] | None = None) -> Path:
    """Write data in the contract's layout (``# `` comment lines first, then header and rows)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cols = data.columns()
    names = list(cols)
    table = np.column_stack([cols[n] for n in names])
    lines = [f"# {c}" for c in (comments if comments is not None else data.comments)]
    lines.append(",".join(names))
    body = "\n".join(",".join(f"{v:.9g}" for v in row) for row in table)
    path.write_text("\n".join(lines) + "\n" + body + "\n")
    return path


def load_measured_csv(path: str | Path, n_floors: int = N_FLOORS_DEFAULT, resample: bool = False) -> MeasuredData:
    """Read and check a measured-data CSV; DataError names the column and the fix.

    resample: a jittery time_s (a logger's timestamps) is interpolated onto its median step instead of
    refused (with a warning); gaps longer than MAX_RESAMPLE_STEP steps are still refused.
    """
    path = Path(path)
    try:
        # size and UTF-8 checked before anything is parsed; the BOM spreadsheets put before time_s dropped
        text = read_text(path, "measured data", DataError, MAX_CSV_BYTES).removeprefix("\ufeff")
    except FileNotFoundError:
        raise DataError(f"measured data {path} not found") from None
    except IsADirectoryError:
        raise DataError(f"measured data {path} is a directory; give the CSV file") from None
    except UnicodeDecodeError:
        raise DataError(f"{path}: not a text CSV file (UTF-8 expected)") from None
    except OSError as exc:
        raise DataError(f"measured data {path} cannot be read ({exc.strerror}); check the path") from None
    comments, rows = [], []
    for line in text.splitlines():
        if line.startswith("#"):
            comments.append(line[1:].strip())
        elif line.strip():
            rows.append(line)
    if len(rows) < 2:
        raise DataError(f"{path}: needs a header row and at least one data row")
    header = [h.strip().strip('"').lstrip("\ufeff") for h in rows[0].rstrip(",").split(",")]
    table = _parse_rows(rows[1:], header, path)
    cols = {name: table[:, i] for i, name in enumerate(header) if name}
    return validate_columns(cols, n_floors, comments, str(path), resample)


def _parse_rows(rows: list[str], header: list[str], path: Path) -> np.ndarray:
    """Numbers as a CSV writes them; Python's literal forms (``1_0`` = 10) are refused, not read."""
    n_cols = len(header)
    out = np.empty((len(rows), n_cols))
    for i, line in enumerate(rows):
        fields = line.rstrip().rstrip(",").split(",")
        if len(fields) != n_cols:
            raise DataError(f"{path}: row {i + 2} has {len(fields)} fields but the header has {n_cols}")
        for j, f in enumerate(fields):
            f = f.strip()
            try:
                if "_" in f:
                    raise ValueError(f)
                out[i, j] = float(f) if f and f.lower() not in ("nan", "na") else np.nan
            except ValueError:
                raise DataError(f"{path}: row {i + 2}, column {header[j] or j + 1}: {f[:40]!r} is not a number; "
                                "write plain decimals (e.g. 10 or 1.0e1, no '_' separators)") from None
    return out


def validate_columns(cols: dict[str, np.ndarray], n_floors: int = N_FLOORS_DEFAULT,
                     comments: list[str] | None = None, source: str = "data", resample: bool = False) -> MeasuredData:
    """The checks of the contract, shared by the CSV reader and by in-memory producers."""
    warnings: list[str] = []
    required = ["time_s", "ground_accel_mps2", *[f"accel_{j}_mps2" for j in range(1, n_floors + 1)]]
    missing = [c for c in required if c not in cols]
    if missing:
        raise DataError(f"{source}: missing required column(s) {', '.join(missing)}; the contract needs "
                        f"{', '.join(required)} (found: {', '.join(cols) or 'none'})")
    known = set(required) | {f"disp_{j}_m" for j in range(1, n_floors + 1)} | {"gap"}  # gap: a recording's export
    if "gap" in cols and np.nansum(cols["gap"]) > 0:  # rows the run did not record: NaN, never interpolated there
        warnings.append(f"{int(np.nansum(cols['gap']))} row(s) marked gap=1 (ticks the run did not record)")
    for c in list(cols):
        if c not in known and not (_FORCE_RE.match(c) or _CMD_RE.match(c)):
            warnings.append(f"column {c!r} is not part of the contract and was ignored")
            del cols[c]
    jittery = _check_time(cols["time_s"], source, resample)
    for c in list(cols):
        if c == "time_s":
            continue
        repaired = _repair_nans(cols[c], c, c in required, source, warnings)
        if repaired is None:
            del cols[c]
        else:
            cols[c] = repaired
    if jittery:
        _resample_uniform(cols, warnings)
    disp_present = [c for c in cols if _DISP_RE.match(c)]
    if disp_present and len(disp_present) != n_floors:
        warnings.append(f"only {', '.join(disp_present)} of the displacement columns present; displacements "
                        "are ignored (give disp_1_m..disp_{n}_m)".replace("{n}", str(n_floors)))
        for c in disp_present:
            del cols[c]
    _check_units(cols, n_floors, source, warnings)
    return from_columns(cols, warnings, comments or [], source)


def _check_time(t: np.ndarray, source: str, resample: bool = False) -> bool:
    """Refuse what no step can fix; True when the step is jittery and resample allows fixing it."""
    if len(t) < 16:
        raise DataError(f"{source}: only {len(t)} samples; a diagnosis needs at least a few seconds of data")
    if not np.all(np.isfinite(t)):
        bad = int(np.flatnonzero(~np.isfinite(t))[0])
        raise DataError(f"{source}: time_s is NaN at sample {bad}; every row needs a time")
    dt = np.diff(t)
    step_s = float(np.median(dt))
    if step_s > MAX_STEP_S:
        unit, per_s = ("ms", "1e3") if step_s < 1e2 else (("us", "1e6") if step_s < 1e5 else ("ns", "1e9"))
        raise DataError(f"{source}: time_s steps by {step_s:.6g} per sample ({1 / step_s:.3g} Hz if seconds): it "
                        f"looks like {unit}; time_s must be in seconds (divide it by {per_s})")
    if np.any(dt <= 0):
        i = int(np.flatnonzero(dt <= 0)[0])
        raise DataError(f"{source}: time_s is not increasing at sample {i + 1} (t={t[i]:.6g} -> {t[i + 1]:.6g} s);"
                        " sort the rows and remove duplicates")
    step = step_s
    jitter = np.max(np.abs(dt - step)) / step
    if jitter <= MAX_STEP_JITTER:
        return False
    i = int(np.argmax(np.abs(dt - step)))
    if resample and dt[i] <= MAX_RESAMPLE_STEP * step:
        return True
    what = "a gap" if dt[i] > MAX_RESAMPLE_STEP * step else "not uniform"
    raise DataError(f"{source}: time_s is {what} (step {dt[i]:.6g} s at sample {i + 1} vs median "
                    f"{step:.6g} s); resample the data onto a uniform step first"
                    + ("" if what == "a gap" else " (quakeloop identify --resample interpolates it)"))


def _resample_uniform(cols: dict[str, np.ndarray], warnings: list[str]) -> None:
    """Every column linearly interpolated onto the median step (the same operation on every channel)."""
    t = cols["time_s"]
    dt = np.diff(t)
    step = float(np.median(dt))
    grid = t[0] + step * np.arange(int(np.floor((t[-1] - t[0]) / step + 1e-9)) + 1)
    for c in list(cols):
        cols[c] = grid if c == "time_s" else np.interp(grid, t, cols[c])
    warnings.append(f"time_s steps vary by up to {100 * np.max(np.abs(dt - step)) / step:.2g} % of the median "
                    f"{step:.6g} s: every column was resampled onto that uniform step (linear interpolation)")


def _nan_runs(x: np.ndarray) -> list[tuple[int, int]]:
    bad = np.isnan(x).astype(int)
    edges = np.diff(np.concatenate([[0], bad, [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True))


def _repair_nans(x: np.ndarray, name: str, required: bool, source: str,
                 warnings: list[str]) -> np.ndarray | None:
    """Interpolate short NaN gaps (warning); a long stretch is an error (required) or drops the column."""
    x = np.asarray(x, dtype=float)
    if np.all(np.isfinite(x)):
        return x
    if np.any(np.isinf(x)):
        raise DataError(f"{source}: column {name} contains inf at sample {int(np.flatnonzero(np.isinf(x))[0])}")
    runs = _nan_runs(x)
    longest = max(b - a for a, b in runs)
    if longest > MAX_GAP_SAMPLES or np.isnan(x[0]) and np.isnan(x[-1]) and len(runs) == 1:
        a, b = max(runs, key=lambda r: r[1] - r[0])
        msg = (f"column {name} has a NaN stretch of {b - a} samples (samples {a}..{b - 1}); gaps up to "
               f"{MAX_GAP_SAMPLES} samples are interpolated")
        if required:
            raise DataError(f"{source}: {msg}; cut the record around it or fill it")
        warnings.append(f"{msg}; the column was dropped")
        return None
    good = np.isfinite(x)
    idx = np.arange(len(x))
    warnings.append(f"column {name}: {int((~good).sum())} NaN sample(s) in {len(runs)} gap(s) interpolated")
    return np.interp(idx, idx[good], x[good])


def _peak(x: np.ndarray) -> float:
    return float(np.max(np.abs(x))) if len(x) else 0.0


def _check_units(cols: dict[str, np.ndarray], n_floors: int, source: str, warnings: list[str]) -> None:
    """Heuristics for the usual unit slips; impossible values are errors, doubtful ones warnings."""
    acc_names = ["ground_accel_mps2", *[f"accel_{j}_mps2" for j in range(1, n_floors + 1)]]
    peaks = {c: _peak(cols[c]) for c in acc_names}
    for c, p in peaks.items():
        if p > 50.0:
            raise DataError(f"{source}: column {c} peaks at {p:.4g} m/s^2 (> 5 g): it looks like cm/s^2 (gal) or "
                            "mm/s^2; convert to m/s^2 (gal / 100)")
    if 0 < max(peaks.values()) < G_SUSPECT_PEAK_MPS2:
        raise DataError(f"{source}: every acceleration column peaks below {G_SUSPECT_PEAK_MPS2} m/s^2 (max "
                        f"{max(peaks.values()):.3g}): ground_accel_mps2, accel_*_mps2 look like g; multiply by 9.80665")
    floor_peaks = [peaks[f"accel_{j}_mps2"] for j in range(1, n_floors + 1)]
    for j, p in enumerate(floor_peaks, start=1):
        others = [q for i, q in enumerate(floor_peaks, start=1) if i != j]
        ref = float(np.median(others)) if others else 0.0
        if ref > 0 and ref / 30.0 < p < ref / 5.0:
            raise DataError(f"{source}: column accel_{j}_mps2 peaks at {p:.3g} m/s^2, about 1/{ref / p:.1f} of the "
                            "other floors: it looks like g; multiply it by 9.80665")
        if ref > 0 and 0 < p <= ref / 30.0:
            warnings.append(f"column accel_{j}_mps2 peaks at {p:.3g} m/s^2, 1/{ref / p:.0f} of the other floors: "
                            "is the sensor working?")
    for j in range(1, n_floors + 1):
        c = f"disp_{j}_m"
        if c in cols and _peak(cols[c]) > 1.0:
            raise DataError(f"{source}: column {c} peaks at {_peak(cols[c]):.4g} m: it looks like mm or cm; "
                            "convert to m (mm / 1000)")
    for c in cols:
        if _FORCE_RE.match(c):
            p = _peak(cols[c])
            if p > 1e6:
                raise DataError(f"{source}: column {c} peaks at {p:.4g} N (> 1 MN): check the load-cell unit (N)")
            if 0 < p < 50.0 and max(peaks.values()) > 0.3:
                warnings.append(f"column {c} peaks at only {p:.3g} N while the floors move: is it in kN? "
                                "(multiply by 1000)")
        if _CMD_RE.match(c):
            lo, hi = float(np.min(cols[c])), float(np.max(cols[c]))
            if hi > 15.0 or lo < -1.0:
                warnings.append(f"column {c} spans {lo:.3g}..{hi:.3g} V, outside a current driver's command range"
                                " (0..1.2 V at NCREE): check its unit (V)")
