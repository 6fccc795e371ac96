"""The runtime's view of a controller, for simulate(): the frames' quantization and the guard around the law.

Lockstep HIL equals offline simulation only up to what the wire does to the numbers: these wrappers apply it
(codec round trips of the sensors and the command, the safety guard), so the equality can be exact.
"""

from __future__ import annotations

import numpy as np

from drivers.codec import RigCodec
from runtime.controllers import Controller
from runtime.guard import SafetyGuard, guard_config


class WireController(Controller):
    """What the runtime does to a controller's view and output, for simulate(): codec, controller, guard, codec."""

    def __init__(self, inner: Controller, rig: object) -> None:
        super().__init__(inner.n_dampers)
        self.inner, self.rig = inner, rig
        self.codec = RigCodec(rig)
        self.guard = SafetyGuard(guard_config(rig))
        self.name = f"wire({inner.name})"
        self.written: list[np.ndarray] = []   # what the runtime records as cmd_V (guard output)
        self._a = np.zeros(rig.n_floors)

    def reset(self) -> None:
        self.inner.reset()
        self.guard = SafetyGuard(guard_config(self.rig))
        self.written = []

    def evaluate(self, accel_mps2: np.ndarray) -> np.ndarray:
        c = self.codec
        for i in range(len(self._a)):
            self._a[i] = c.decode(c.encode_accel(i, float(accel_mps2[i]), 0)).accel_mps2
        out = self.guard.apply(self.inner.evaluate(self._a), 0)
        self.written.append(out.copy())
        for j in range(self.n_dampers):
            self._out[j] = c.decode(c.encode_command(j, float(out[j]), 0)).cmd_V
        return self._out


class WireForceController(WireController):
    """WireController for a force-sensing law: the measured forces go through the load cells' codec too."""

    def __init__(self, inner: Controller, rig: object) -> None:
        super().__init__(inner, rig)
        self._f = np.zeros(rig.n_dampers)  # type: ignore[attr-defined]

    def sense_force(self, force_N: np.ndarray) -> None:
        c = self.codec
        for d in range(len(self._f)):
            self._f[d] = c.decode(c.encode_force(d, float(force_N[d]), 0)).force_N
        self.inner.sense_force(self._f)  # type: ignore[attr-defined]
