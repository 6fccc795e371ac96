"""A FIS on what the observer estimates and the load cells measure, with outputs that may switch.

The thesis's FLC reads the three floor accelerations and its centroid output is the command; that form
runs in the HIL loop's compiled tick (``fis.controller.FISController``). A FIS whose inputs have other
sources (``drift:N``, ``drift_vel:N`` from the Kalman filter ``control.observer.FloorAccelObserver``,
``force:X`` from damper X's load cell, ``accel:N`` in any order) or whose outputs switch is this
controller: each tick it runs the observer on the tick's accelerations and forces, gathers the inputs
in the FIS's order into a preallocated vector (one matrix-vector product over [accel, x_hat, force]),
evaluates the compiled single-FIS engine and applies the switches. It is ``ForceSensing``: the caller
hands it the tick's measured forces with ``sense_force`` before ``evaluate``.

In the HIL loop the same tick runs compiled (``runtime.fused_tick``: ``control.observer.observe_step``,
``select_inputs``, the FIS kernel, ``fis.switch.switch_outputs``) on this object's own arrays
(``tick_arrays``), so its observer state, inputs, firing and output read as after an ``evaluate``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numba as nb
import numpy as np

import fis as fis_files
from control.observer import FloorAccelObserver, ObserverConfig, dot_row
from core.errors import ConfigError
from fis.compiled import DEFAULT_GRID_POINTS, CompiledFIS
from fis.model import FIS, parse_source
from fis.switch import apply_switches, switch_array, switch_table
from runtime.controllers import Controller
from sim_plant.plant import System


def feature_matrix(fis: FIS, system: System, where: str = "") -> np.ndarray:
    """S (n_inputs x (n + 2n + n_dampers)): input i = S[i] @ [accel; x_hat; force].

    x_hat = [floor displacements relative to the ground; their velocities] (the observer's state), so a
    story's drift is floor N minus floor N-1 (floor 0 = ground). ConfigError names the input's JSON path
    when the system has no such floor, story or damper.
    """
    n, nd = system.n_floors, system.n_dampers
    names = system.damper_names
    S = np.zeros((fis.n_inputs, 3 * n + nd))
    for i, src in enumerate(fis.sources):
        kind, index = parse_source(src)
        path = f"{where}: inputs[{i}].source" if where else f"inputs[{i}].source"
        if kind == "force":
            if index not in names:
                raise ConfigError(f"{path}={src!r}: system {system.name!r} has dampers {', '.join(names)}; "
                                  f"use force:{names[0]}" + (f" .. force:{names[-1]}" if nd > 1 else ""))
            S[i, 3 * n + names.index(index)] = 1.0
            continue
        if not 1 <= int(index) <= n:
            what = "floors" if kind == "accel" else "stories"
            raise ConfigError(f"{path}={src!r}: system {system.name!r} has {n} {what}; use {kind}:1 .. {kind}:{n}")
        k = int(index) - 1
        if kind == "accel":
            S[i, k] = 1.0
            continue
        base = n if kind == "drift" else 2 * n  # displacements, then velocities, in x_hat
        S[i, base + k] = 1.0
        if k > 0:
            S[i, base + k - 1] = -1.0
    return S


@nb.njit(inline="always")
def select_inputs(S: np.ndarray, z: np.ndarray, features: np.ndarray) -> None:
    """features = S @ z in compiled code (what evaluate's np.dot computes: each row has at most two non-zeros,
    so the sum is exact in any order)."""
    for i in range(features.shape[0]):
        features[i] = dot_row(S, i, z)


def force_sources_without_load_cell(fis: FIS, load_cells: Sequence[str]) -> list[str]:
    """The FIS's ``force:X`` sources whose damper X has no load cell on the rig's bus (``load_cells``: names)."""
    return [src for src in fis.sources if src.startswith("force:") and src.split(":", 1)[1] not in load_cells]


def observer_config(fis: FIS) -> ObserverConfig:
    """The FIS's own observer noise levels, else the default ones."""
    return ObserverConfig(**fis.observer) if fis.observer else ObserverConfig()


class FISObserverController(Controller):
    """A FIS whose inputs are observer states, forces or accelerations; switching outputs give on/off."""

    def __init__(self, fis: FIS, system: System, n_grid: int = DEFAULT_GRID_POINTS, source: str = "") -> None:
        where = source or f"FIS {fis.name!r}"
        fis.validate()
        if fis.n_outputs != system.n_dampers:
            raise ConfigError(f"{where} has {fis.n_outputs} outputs but system {system.name!r} has "
                              f"{system.n_dampers} dampers; use a FIS with one voltage output per damper")
        super().__init__(system.n_dampers)
        self.fis = fis
        self.system = system
        self.source = source
        self.name = f"FIS {fis.name}"
        self.compiled = CompiledFIS(fis, n_grid=n_grid)
        self.select = feature_matrix(fis, system, source)
        self.observer = FloorAccelObserver(system, observer_config(fis)) if fis.needs_observer else None
        self._z = np.zeros(self.select.shape[1])  # [accel; x_hat; force]
        self._bind_views()
        self.features = np.zeros(fis.n_inputs)
        self._switches = switch_table(fis)

    def _bind_views(self) -> None:
        n = self.system.n_floors
        self._accel = self._z[:n]
        self._x_hat = self._z[n:3 * n]
        self._force = self._z[3 * n:]

    def __getstate__(self) -> dict:
        """Pickled without the views into ``_z``: a pickle copies a view, and the restored controller would
        write its accelerations and forces into arrays the feature product never reads (the deploy verifier
        ships controllers by pickle)."""
        state = dict(self.__dict__)
        for key in ("_accel", "_x_hat", "_force"):
            del state[key]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._bind_views()

    @classmethod
    def from_file(cls, path: str | Path, system: System, n_grid: int = DEFAULT_GRID_POINTS) -> FISObserverController:
        return cls(fis_files.load(path), system, n_grid=n_grid, source=str(path))

    @property
    def firing(self) -> np.ndarray:
        """Per-rule firing strengths of the last ``evaluate`` call (reused buffer)."""
        return self.compiled.firing

    def reset(self) -> None:
        if self.observer is not None:
            self.observer.reset()
        self._z[:] = 0.0

    def sense_force(self, force_N: np.ndarray) -> None:
        self._force[:] = force_N

    def tick_arrays(self) -> dict[str, np.ndarray]:
        """What a compiled tick needs to do ``sense_force`` + ``evaluate``: the observer's matrices (contiguous
        copies; stand-ins without an observer), and this object's own state and buffers (the
        observer's prediction and estimate, [accel; x_hat; force], the inputs, the output), S and the switches."""
        obs = self.observer
        n_y = self.system.n_floors
        if obs is None:
            empty = np.zeros((1, 1))
            matrices = {"Ca": empty, "Da": empty, "gain": empty, "Ad": empty, "Bf": empty}
            state = {"pred": np.zeros(1), "x_hat": np.zeros(1)}
        else:
            matrices = {name: np.array(getattr(obs, name), dtype=np.float64, order="C")
                        for name in ("Ca", "Da", "gain", "Ad", "Bf")}
            state = {"pred": obs.prediction, "x_hat": obs.x_hat}
        return {**matrices, **state, "innovation": np.zeros(n_y), "select": np.ascontiguousarray(self.select),
                "z": self._z, "features": self.features, "switches": switch_array(self._switches, self.n_dampers),
                "out": self._out}

    def evaluate(self, accel_mps2: np.ndarray) -> np.ndarray:
        self._accel[:] = accel_mps2
        if self.observer is not None:
            self._x_hat[:] = self.observer.update(self._accel, self._force)
        np.dot(self.select, self._z, out=self.features)
        return self.evaluate_features(self.features)

    def evaluate_features(self, features: np.ndarray) -> np.ndarray:
        """The command for an input vector in the FIS's own order (what ``quakeloop fis eval`` takes)."""
        return apply_switches(self.compiled.evaluate(features), self._switches, self._out)
