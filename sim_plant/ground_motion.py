"""Ground motions: the thesis's artificial training earthquake, the built-in records and a user's files.

Every motion comes out as a ``GroundMotion``: absolute ground acceleration in m/s^2 on a uniform
step, with the name and the source it came from. Records are resampled by linear interpolation
(the plant's first-order hold: the ground acceleration is linear between samples, so resampling
linearly changes nothing the plant sees) and scaled to a peak ground acceleration in gal.

``load_record(spec, dt_s, pga_gal)`` is the one entry point: ``spec`` is a built-in name
(``RECORD_NAMES``) or a path to a file (``sim_plant.record_files`` reads PEER NGA ``.AT2``,
time/acceleration text or CSV, one column with ``record_dt_s``, a measured-data CSV).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from core.errors import DataError, UsageError

RECORDS_DIR = Path(__file__).parent / "records"
G_MPS2 = 9.80665


@dataclass(frozen=True)
class GroundMotion:
    name: str
    dt_s: float
    accel_mps2: np.ndarray
    source: str = ""
    #: what the reader had to assume (a unit missing from the file); the CLIs print them on stderr
    warnings: tuple[str, ...] = ()

    @property
    def duration_s(self) -> float:
        return self.dt_s * (len(self.accel_mps2) - 1)

    @property
    def pga_gal(self) -> float:
        return float(np.max(np.abs(self.accel_mps2)) * 100.0)

    def resampled(self, dt_s: float) -> GroundMotion:
        if abs(dt_s - self.dt_s) < 1e-12:
            return self
        t_old = np.arange(len(self.accel_mps2)) * self.dt_s
        t_new = np.arange(0.0, t_old[-1] + 1e-12, dt_s)
        return replace(self, dt_s=dt_s, accel_mps2=np.interp(t_new, t_old, self.accel_mps2))

    def scaled_to(self, pga_gal: float) -> GroundMotion:
        if not np.isfinite(pga_gal) or pga_gal < 0:
            raise UsageError(f"PGA {pga_gal} gal must be a non-negative number (100 and 200 gal in the thesis)")
        peak = np.max(np.abs(self.accel_mps2))
        factor = 0.0 if peak == 0 else pga_gal / 100.0 / peak
        return replace(self, accel_mps2=self.accel_mps2 * factor)


def _floats_after_comments(path: Path, comment: str) -> np.ndarray:
    rows = [line for line in path.read_text().splitlines() if line.strip() and not line.startswith(comment)]
    return np.array([float(v) for line in rows for v in line.split()])


def _two_column(path: Path, comment: str = "%") -> np.ndarray:
    data = np.loadtxt(path, comments=comment)
    if data.ndim != 2 or data.shape[1] < 1:
        raise DataError(f"{path}: expected columns of accelerations")
    return data[:, 0]


def _cdmg_v2_channel(path: Path, channel: int) -> tuple[np.ndarray, float]:
    """Accelerations of one channel (1-based) of a CWB/CDMG Vol-2 file, and its dt."""
    lines = path.read_text().splitlines()
    starts = [i for i, line in enumerate(lines) if "points of accel data" in line]
    if len(starts) < channel:
        raise DataError(f"{path}: found {len(starts)} accel blocks, need channel {channel}")
    head = lines[starts[channel - 1]].split()
    n_points = int(head[0])
    dt = float(head[head.index("at") + 1])
    values: list[float] = []
    i = starts[channel - 1] + 1
    while len(values) < n_points:
        line = lines[i]
        values += [float(line[j:j + 10]) for j in range(0, len(line.rstrip()), 10)]
        i += 1
    return np.array(values[:n_points]), dt


def _el_centro() -> GroundMotion:
    a_g = _floats_after_comments(RECORDS_DIR / "elcentro_1940_ns.dat", "#")
    return GroundMotion("el_centro", 0.02, a_g * G_MPS2, "El Centro 1940 N-S (Chopra), elcentro_1940_ns.dat")


def _kobe() -> GroundMotion:
    a = _two_column(RECORDS_DIR / "kobe_1995_jma.txt")
    return GroundMotion("kobe", 0.005, a / 100.0, "Kobe 1995 JMA N-S, kobe_1995_jma.txt")


def _tcu076() -> GroundMotion:
    a, dt = _cdmg_v2_channel(RECORDS_DIR / "chichi_1999_tcu076.V2", channel=2)
    return GroundMotion("tcu076", dt, a / 100.0, "Chi-Chi 1999 TCU076 N-S (360 deg), chichi_1999_tcu076.V2")


def _tcu082() -> GroundMotion:
    a = _two_column(RECORDS_DIR / "chichi_1999_tcu068.txt")
    return GroundMotion("tcu082", 0.005, a / 100.0,
                        "Chi-Chi 1999 TCU068 N-S standing in for TCU082 (no public copy), chichi_1999_tcu068.txt")


RECORDED = {"el_centro": _el_centro, "kobe": _kobe, "tcu076": _tcu076, "tcu082": _tcu082}
RECORD_NAMES = ("artificial", *RECORDED)


def artificial_earthquake(dt_s: float = 0.001, seed: int = 2006, duration_s: float = 30.0,
                          wg_rad_s: float = 2 * np.pi, zeta_g: float = 0.3, tb_s: float = 7.0,
                          tc_s: float = 12.0, decay_per_s: float = 0.3) -> GroundMotion:
    """The thesis's training earthquake (section 2.3): shaped white noise times an envelope.

    Shaping filter: Kanai-Tajimi, H(s) = (2 zg wg s + wg^2) / (s^2 + 2 zg wg s + wg^2), wg = 2 pi rad/s
    (1 Hz), zg = 0.3 (the thesis's eq. 8 is garbled; this is the form we document). Envelope
    I(t) = (t/tb)^2 below tb, 1 up to tc, exp(-a (t - tc)) after; unscaled (use ``scaled_to``).
    """
    from scipy import signal  # imported here: it costs ~1 s, and every CLI start pays it otherwise

    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s + 1e-12, dt_s)
    noise = rng.standard_normal(len(t)) / np.sqrt(dt_s)
    kt = signal.lti([2 * zeta_g * wg_rad_s, wg_rad_s**2], [1.0, 2 * zeta_g * wg_rad_s, wg_rad_s**2])
    _, shaped, _ = signal.lsim(kt, noise, t)
    env = np.where(t < tb_s, (t / tb_s) ** 2, np.where(t <= tc_s, 1.0, np.exp(-decay_per_s * (t - tc_s))))
    return GroundMotion("artificial", dt_s, shaped * env,
                        f"Kanai-Tajimi (wg={wg_rad_s:.3f} rad/s, zg={zeta_g}) white noise, seed {seed}, "
                        f"envelope tb={tb_s} tc={tc_s} a={decay_per_s}")


def is_record_name(spec: str) -> bool:
    """True for a built-in record's name, False for anything else (a path to a record file)."""
    return spec in RECORD_NAMES


def motion_from_file(path: str | Path, units: str | None = None, record_dt_s: float | None = None) -> GroundMotion:
    """A record file as a GroundMotion on its own step, in m/s^2, unscaled (see ``sim_plant.record_files``)."""
    from sim_plant.record_files import read_record_file, to_mps2

    raw = read_record_file(Path(path), units=units, record_dt_s=record_dt_s)
    accel_mps2, warnings = to_mps2(raw)
    unit = f"{raw.unit or 'g'} ({raw.unit_source or 'assumed'})"
    return GroundMotion(raw.path.stem, raw.dt_s, accel_mps2,
                        f"{raw.path} ({raw.file_format}, dt {raw.dt_s:g} s, unit {unit})", tuple(warnings))


def load_record(spec: str, dt_s: float | None = None, pga_gal: float | None = None, seed: int = 2006, *,
                units: str | None = None, record_dt_s: float | None = None) -> GroundMotion:
    """A motion by built-in name or file path, on the step dt_s (None: the record's own), scaled to pga_gal.

    pga_gal (gal = cm/s^2) None plays a record as recorded (the artificial quake has no unit of its own
    and needs one); units (g, mps2, gal) and record_dt_s are for files only (``sim_plant.record_files``).
    """
    if pga_gal is not None and (not np.isfinite(pga_gal) or pga_gal <= 0):  # 0: every J would be 0/0
        raise UsageError(f"--pga-gal {pga_gal}: the PGA must be > 0 gal (J1-J4 are ratios to the passive-off "
                         "response; 100 and 200 gal in the thesis)")
    if is_record_name(spec) and (units is not None or record_dt_s is not None):
        raise UsageError(f"--record {spec}: --record-units and --record-dt-s are for record files, not built-ins")
    if spec == "artificial":
        if pga_gal is None:
            raise UsageError("--record artificial: the artificial quake needs --pga-gal (100 in the thesis)")
        motion = artificial_earthquake(dt_s=dt_s or 0.001, seed=seed)
    elif spec in RECORDED:
        motion = RECORDED[spec]()
    elif Path(spec).suffix or Path(spec).exists():
        motion = motion_from_file(spec, units=units, record_dt_s=record_dt_s)
    else:
        raise UsageError(f"unknown record {spec!r}; choose one of: {', '.join(RECORD_NAMES)}, or give a record "
                         "file (.AT2, .csv, .txt)")
    if dt_s is not None:
        motion = motion.resampled(dt_s)
    return motion if pga_gal is None else motion.scaled_to(pga_gal)
