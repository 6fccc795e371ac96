"""A FIS damper model for the plant: the thesis's ANFIS damper FIS behind the ``StatelessDamper`` protocol.

File: a quakeloop-fis JSON (``fis.json_format``) with an extra ``"damper"`` object written by
``quakeloop characterize``, or a MATLAB ``.fis`` file (the thesis's ``b1_seat_222b.fis`` kind).
The ``"damper"`` object says what the FIS's inputs and output mean:

    "damper": {"name": "A", "inputs": {"disp": "mm", "vel": "cm/s", "volt": "V"},
               "output": {"force": "N", "sign": "resisting"},
               "seat": {"widths": [0.7, 0.5, 0.0], "shape_b": 2.0}, ...}

``sign = "resisting"`` (the load-cell convention of the characterization data: positive while the
damper extends) means the force on the floor above is minus the output; ``"floor_above"`` means the
output already is that force. The seat (see ``fis.anfis``) multiplies the FIS output by (1 - s): the
plain FIS in the file is the unseated model, and evaluated here a damper at exactly zero drift and
drift velocity gives exactly 0 N, so a structure at rest stays at rest. A ``.fis`` file carries no
metadata: the thesis's units (mm, cm/s, V, N resisting) are assumed and its own seat rule, if any, is
all the seat there is.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from numba import njit

from core.errors import ConfigError, FISFileError
from fis.anfis import Seat
from fis.compiled import CompiledFIS
from fis.model import FIS

#: factor from SI (m, m/s) to each FIS input unit
DISP_UNITS = {"mm": 1000.0, "cm": 100.0, "m": 1.0}
VEL_UNITS = {"cm/s": 100.0, "mm/s": 1000.0, "m/s": 1.0}
#: factor from each FIS output unit to N
FORCE_UNITS = {"N": 1.0, "kN": 1000.0}
SIGNS = {"resisting": -1.0, "floor_above": 1.0}

DEFAULT_META = {"inputs": {"disp": "mm", "vel": "cm/s", "volt": "V"}, "output": {"force": "N", "sign": "resisting"}}


class FISDamper:
    """Force on the floor above (N) from a 3-input damper FIS (displacement, velocity, voltage)."""

    def __init__(self, name: str, fis: FIS, meta: dict | None = None, source: str = "") -> None:
        meta = {**DEFAULT_META, **(meta or {})}
        where = source or name
        if fis.n_inputs != 3 or fis.n_outputs != 1:
            raise ConfigError(f"damper FIS {where}: has {fis.n_inputs} inputs / {fis.n_outputs} outputs; a damper "
                              "model needs 3 inputs (displacement, velocity, voltage) and 1 output (force)")
        self.name = name
        self.fis = fis
        self.source = source
        self._disp = _lookup(DISP_UNITS, meta["inputs"].get("disp", "mm"), "inputs.disp", where)
        self._vel = _lookup(VEL_UNITS, meta["inputs"].get("vel", "cm/s"), "inputs.vel", where)
        self._force = _lookup(FORCE_UNITS, meta["output"].get("force", "N"), "output.force", where)
        self._force *= _lookup(SIGNS, meta["output"].get("sign", "resisting"), "output.sign", where)
        seat = meta.get("seat")
        self.seat = None if seat is None else Seat(tuple(float(w) for w in seat["widths"]),
                                                   float(seat.get("shape_b", 2.0)))
        self._compiled = CompiledFIS(fis)
        self._seat_a = np.zeros(3) if self.seat is None else np.array(self.seat.widths, dtype=float)
        self._seat_b = 2.0 if self.seat is None else self.seat.shape_b
        self._X = np.zeros((0, 3))
        self._out = np.zeros((0, 1))

    def fis_inputs(self, drift_m: np.ndarray, vel_mps: np.ndarray, cmd_V: np.ndarray) -> np.ndarray:
        """(N, 3) inputs in the FIS's units, in a buffer reused across calls of the same size."""
        drift = np.asarray(drift_m, dtype=float).reshape(-1)
        n = drift.shape[0]
        if self._X.shape[0] != n:
            self._X = np.zeros((n, 3))
            self._out = np.zeros((n, 1))
        _fill_inputs(self._X, drift, np.broadcast_to(np.asarray(vel_mps, dtype=float), (n,)),
                     np.broadcast_to(np.asarray(cmd_V, dtype=float), (n,)), self._disp, self._vel)
        return self._X

    def output(self, X: np.ndarray, scale: float = 1.0) -> np.ndarray:
        """scale x the seated FIS output (own units and sign; what characterization compares)."""
        X = np.ascontiguousarray(X, dtype=float)
        out = self._out if self._out.shape[0] == X.shape[0] else None
        core = self._compiled.evaluate_batch(X, out=out)[:, 0]
        result = np.empty(X.shape[0])
        _seat_scale(X, core, self._seat_a, self._seat_b, scale, result)
        return result

    def force_N(self, drift_m: np.ndarray, vel_mps: np.ndarray, cmd_V: np.ndarray) -> np.ndarray:
        """Force on the floor above (N, +x), vectorized over a population (the plant's hot path)."""
        return self.output(self.fis_inputs(drift_m, vel_mps, cmd_V), self._force)


@njit(cache=True)
def _fill_inputs(X: np.ndarray, drift: np.ndarray, vel: np.ndarray, cmd: np.ndarray, k_disp: float,
                 k_vel: float) -> None:
    for i in range(X.shape[0]):
        X[i, 0] = drift[i] * k_disp
        X[i, 1] = vel[i] * k_vel
        X[i, 2] = cmd[i]


@njit(cache=True)
def _seat_scale(X: np.ndarray, core: np.ndarray, seat_a: np.ndarray, seat_b: float, scale: float,
                out: np.ndarray) -> None:
    """out = scale (1 - s) core with s the seat's gbell product (same arithmetic as fis.anfis.Seat)."""
    seated = False
    for j in range(seat_a.shape[0]):
        seated = seated or seat_a[j] > 0.0
    for i in range(X.shape[0]):
        s = 1.0 if seated else 0.0  # no seated input: no seat
        for j in range(seat_a.shape[0]):
            if seat_a[j] > 0.0:
                t = (X[i, j] / seat_a[j]) ** 2
                s /= 1.0 + t**seat_b
        out[i] = scale * ((1.0 - s) * core[i]) + 0.0  # + 0.0 turns -0.0 into 0.0


def _lookup(table: dict[str, float], key: str, field: str, where: str) -> float:
    if key not in table:
        raise ConfigError(f"damper FIS {where}: damper.{field}={key!r}; use one of {', '.join(table)}")
    return table[key]


def load_fis_damper(path: str | Path) -> FISDamper:
    """A damper model from a characterization JSON (or a MATLAB .fis file with the thesis's units)."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"damper model {path} not found; make it with `quakeloop characterize --out {path}`")
    if path.suffix == ".fis":
        return FISDamper(path.stem, _load_matlab(path), None, str(path))
    from fis.json_format import loads_json

    text = path.read_text(encoding="utf-8")
    fis = loads_json(text, source=str(path))
    meta = json.loads(text).get("damper")
    if meta is not None and not isinstance(meta, dict):
        raise FISFileError(f"{path}: \"damper\" must be an object (units, sign, seat)")
    name = str((meta or {}).get("name", path.stem))
    return FISDamper(name, fis, meta, str(path))


def _load_matlab(path: Path) -> FIS:
    try:
        from fis.matlab_fis import load_fis  # the FIS engine's MATLAB reader
    except ImportError:
        raise ConfigError(f"{path}: reading MATLAB .fis files needs fis.matlab_fis, which is not available; "
                          "convert the file to JSON with `quakeloop fis convert`") from None
    return load_fis(path)
