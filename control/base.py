"""What a law needs beyond the accelerometers: the dampers' measured forces, and an observer.

The ``Controller`` interface hands ``evaluate`` the floor accelerations only. Laws that also read the
dampers' load cells are ``ForceSensing`` (``core.interfaces``, repeated here): the caller gives them the
tick's measured forces with ``sense_force`` right before ``evaluate`` (``analysis.simulation.simulate``
with the plant's forces, the HIL loop with the forces its reader decoded from the load-cell frames). A law
that is never given a force sees zero force, which makes the observer a pure accelerometer filter rather
than a crash.
"""

from __future__ import annotations

from abc import abstractmethod

import numpy as np

from control.observer import FloorAccelObserver, ObserverConfig
from core.interfaces import ForceSensing
from runtime.controllers import Controller
from sim_plant.plant import System

__all__ = ["ForceSensing", "ObserverController"]


class ObserverController(Controller):
    """A law on the observer's state estimate and the measured forces; on/off voltages out."""

    def __init__(self, system: System, v_max_V: float, observer: ObserverConfig | None = None) -> None:
        super().__init__(system.n_dampers)
        self.system = system
        self.v_max_V = float(v_max_V)
        self.observer_config = observer or ObserverConfig()
        self.observer = FloorAccelObserver(system, self.observer_config)
        self._force = np.zeros(system.n_dampers)
        self._stories = np.array(system.stories, dtype=int)

    def reset(self) -> None:
        self.observer.reset()
        self._force[:] = 0.0

    def sense_force(self, force_N: np.ndarray) -> None:
        self._force[:] = force_N

    def evaluate(self, accel_mps2: np.ndarray) -> np.ndarray:
        x_hat = self.observer.update(np.asarray(accel_mps2, dtype=float), self._force)
        on = self.switch_on(x_hat, self._force)
        self._out[:] = np.where(on, self.v_max_V, 0.0)
        return self._out

    def drift_velocity_mps(self, x_hat: np.ndarray) -> np.ndarray:
        """Estimated velocity across each damper's story (floor s minus floor s-1)."""
        n = self.system.n_floors
        v = x_hat[n:]
        below = np.where(self._stories >= 2, v[np.maximum(self._stories - 2, 0)], 0.0)
        return v[self._stories - 1] - below

    @abstractmethod
    def switch_on(self, x_hat: np.ndarray, force_N: np.ndarray) -> np.ndarray:
        """Boolean per damper: full voltage this tick."""
