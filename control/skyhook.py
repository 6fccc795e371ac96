"""On-off skyhook: switch a damper on when the force it can give points the way a sky-fixed damper's would.

A damper resists the velocity across its story (v_rel); a skyhook damper would push the floor above
against its absolute velocity (v_abs). Both forces have the same sign when v_abs v_rel > 0: then the
damper is switched on. The absolute floor velocity comes from the floor's own accelerometer, integrated
with a leak (a first-order high-pass at ``leak_Hz``) so that an offset does not wind the estimate up;
v_rel comes from the observer (a story-1 damper's drift velocity is the floor's velocity relative to the
ground, which no accelerometer integration gives without a ground sensor).
"""

from __future__ import annotations

import numpy as np

from control.base import ObserverController
from control.observer import ObserverConfig
from core.errors import ConfigError
from sim_plant.plant import System


class Skyhook(ObserverController):
    def __init__(self, system: System, v_max_V: float, leak_Hz: float = 0.1,
                 observer: ObserverConfig | None = None) -> None:
        super().__init__(system, v_max_V, observer)
        if not np.isfinite(leak_Hz) or leak_Hz <= 0:
            raise ConfigError(f"skyhook.leak_Hz={leak_Hz} must be a positive frequency (Hz)")
        self.name = "skyhook"
        self._dt_s = system.dt_s
        self._keep = float(np.exp(-2 * np.pi * leak_Hz * system.dt_s))
        self.abs_velocity_mps = np.zeros(system.n_floors)
        self._accel = np.zeros(system.n_floors)

    def reset(self) -> None:
        super().reset()
        self.abs_velocity_mps[:] = 0.0

    def evaluate(self, accel_mps2: np.ndarray) -> np.ndarray:
        self._accel[:] = accel_mps2
        self.abs_velocity_mps[:] = self._keep * self.abs_velocity_mps + self._dt_s * self._accel
        return super().evaluate(accel_mps2)

    def switch_on(self, x_hat: np.ndarray, force_N: np.ndarray) -> np.ndarray:
        return self.abs_velocity_mps[self._stories - 1] * self.drift_velocity_mps(x_hat) > 0
