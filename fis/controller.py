"""The compiled FIS as a runtime controller: floor accelerations (m/s^2) in, damper voltages out.

The FIS is compiled once (``from_file`` at deploy time); each tick is one kernel call with no
allocation. ``firing`` holds the last tick's per-rule firing strengths for telemetry.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

import fis as fis_files
from core.errors import ConfigError
from core.interfaces import Controller
from fis.compiled import DEFAULT_GRID_POINTS, CompiledFIS
from fis.model import FIS

#: the thesis controller reads the absolute accelerations of floors 1, 2, 3
N_FLOOR_INPUTS = 3


class FISController(Controller):
    """A FIS with 3 inputs (floor 1..3 accelerations) and one output per damper (volts)."""

    def __init__(self, fis: FIS, n_dampers: int, n_grid: int = DEFAULT_GRID_POINTS, source: str = "") -> None:
        where = source or f"FIS {fis.name!r}"
        if not fis.is_accel_only:
            raise ConfigError(f"{where} reads {', '.join(fis.sources)}"
                              + (" and switches its output" if fis.switches else "")
                              + "; this controller takes floor accelerations 1..3 in order only: load it through "
                              "control.registry.build_controller (sim, evaluate, run do)")
        if fis.n_inputs != N_FLOOR_INPUTS:
            raise ConfigError(f"{where} has {fis.n_inputs} inputs; a controller FIS needs {N_FLOOR_INPUTS} "
                              "(absolute accelerations of floors 1, 2, 3 in m/s^2)")
        if fis.n_outputs != n_dampers:
            raise ConfigError(f"{where} has {fis.n_outputs} outputs but the system has {n_dampers} dampers; "
                              "use a FIS with one voltage output per damper")
        super().__init__(n_dampers)
        self.fis = fis
        self.compiled = CompiledFIS(fis, n_grid=n_grid)
        self.name = f"FIS {fis.name}"
        self.source = source

    @classmethod
    def from_file(cls, path: str | Path, n_dampers: int, n_grid: int = DEFAULT_GRID_POINTS) -> FISController:
        """Load (.json or MATLAB .fis), validate, compile."""
        return cls(fis_files.load(path), n_dampers, n_grid=n_grid, source=str(path))

    @property
    def firing(self) -> np.ndarray:
        """Per-rule firing strengths of the last ``evaluate`` call (reused buffer)."""
        return self.compiled.firing

    def evaluate(self, accel_mps2: np.ndarray) -> np.ndarray:
        return self.compiled.evaluate(accel_mps2)

    def evaluate_batch(self, accel_mps2: np.ndarray) -> np.ndarray:
        return self.compiled.evaluate_batch(np.atleast_2d(accel_mps2))
