"""Offline closed-loop simulation: a controller against the software plant on a ground motion.

The loop is the HIL loop without the bus: read the plant's sensors at tick k, evaluate the
controller, and apply the command from tick k + command_delay_ticks on (the HIL runtime's one-tick
delay), so a lockstep HIL run reproduces this sample for sample. Constant commands (passive) take
the compiled path that steps a whole population without per-tick Python.

Same limits as the rig: a command is clamped to its damper's rating (``cmd_max_V``; the rig's guard
clamps to the rig's limit, which may only be lower), a non-finite command or response is refused (the
rig would go to its safe state; a NaN J would otherwise print as a result), and a ground motion beyond
``MAX_PGA_GAL`` is refused (``load_record`` refuses a PGA of 0: J1-J4 are ratios to passive-off, 0/0).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from control.base import ForceSensing
from core.errors import UsageError
from runtime.controllers import Controller
from sim_plant.ground_motion import GroundMotion
from sim_plant.plant import SimulatedPlant, System, run_constant_command_span, run_constant_history

#: ticks between progress-bar updates (2 s of record at 1 kHz)
PROGRESS_TICKS = 2000
#: the largest PGA simulated (gal): about 5 g, above any recorded earthquake; beyond it numbers are meaningless
MAX_PGA_GAL = 5000.0
#: a damper model without its own rating: the NCREE dampers' 1.2 V (passive-on)
DEFAULT_CMD_MAX_V = 1.2


def damper_ratings_V(system: System) -> np.ndarray:
    """Each damper's command rating (V): the model's ``cmd_max_V``, what its current driver accepts."""
    return np.array([float(getattr(d.model, "cmd_max_V", DEFAULT_CMD_MAX_V)) for d in system.dampers])


def check_motion(motion: GroundMotion) -> None:
    """Refuse a non-finite motion or one no structure survives (> 5 g). A still ground (PGA 0) is simulated (a zero
    response); the record loader refuses ``--pga-gal 0``, where J1-J4 would be 0/0."""
    peak_gal = motion.pga_gal
    if not np.isfinite(peak_gal) or not np.all(np.isfinite(motion.accel_mps2)):
        raise UsageError(f"ground motion {motion.name!r} has non-finite samples; check the record or --pga-gal")
    if peak_gal > MAX_PGA_GAL:
        raise UsageError(f"ground motion {motion.name!r} has PGA {peak_gal:g} gal, above {MAX_PGA_GAL:g} gal "
                         "(5 g, more than any recorded earthquake); give a --pga-gal the frame could see")


def _check_finite(name: str, what: str, values: np.ndarray, dt_s: float) -> None:
    bad: np.ndarray | list[int] = \
        np.flatnonzero(~np.all(np.isfinite(values.reshape(len(values), -1)), axis=1)) if values.size else []
    if len(bad):
        raise UsageError(f"{name}: non-finite {what} at t = {bad[0] * dt_s:.3f} s (the rig would enter its safe "
                         "state there); check the controller's output universe and the record")


def _progress(total: int, desc: str, enabled: bool) -> Any:  # a tqdm bar (tqdm has no hints) or None
    """A tqdm bar on stderr when enabled (and stderr is a terminal), else None."""
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="tick", unit_scale=True, disable=None, leave=False)


@dataclass
class Response:
    """Time histories of one run (tick k at t = k dt)."""

    t_s: np.ndarray
    ground_accel_mps2: np.ndarray
    disp_m: np.ndarray        # (N, n) floor displacement relative to the ground
    vel_mps: np.ndarray       # (N, n)
    drift_m: np.ndarray       # (N, n) inter-story drift, story s = floor s - floor s-1
    accel_mps2: np.ndarray    # (N, n) absolute floor acceleration (what accelerometers measure)
    force_N: np.ndarray       # (N, nd) force each damper applies to the floor above its story
    cmd_V: np.ndarray         # (N, nd) command acting over the step after tick k
    damper_names: tuple[str, ...] = ()
    controller: str = ""

    def peak_drift_m(self) -> np.ndarray:
        return np.max(np.abs(self.drift_m), axis=0)

    def peak_accel_mps2(self) -> np.ndarray:
        return np.max(np.abs(self.accel_mps2), axis=0)

    def rms_drift_m(self) -> np.ndarray:
        return np.sqrt(np.mean(self.drift_m**2, axis=0))

    def rms_accel_mps2(self) -> np.ndarray:
        return np.sqrt(np.mean(self.accel_mps2**2, axis=0))

    def peak_force_N(self) -> dict[str, float]:
        if self.force_N.shape[1] == 0:
            return {}
        peaks = np.max(np.abs(self.force_N), axis=0)
        return {name: float(v) for name, v in zip(self.damper_names, peaks, strict=True)}


def simulate(system: System, controller: Controller, motion: GroundMotion, progress: bool = False,
             compiled: bool = True) -> Response:
    """Run controller on system under motion (resampled to the system's step) and keep every tick.

    A constant command on Bouc-Wen dampers (passive, the bare frame) runs in one compiled call,
    bit-identical to the per-tick loop that every other controller takes (compiled=False forces the
    loop; tests compare the two). progress shows a tqdm bar on stderr (a FIS controller takes seconds).
    """
    check_motion(motion)
    if controller.bare_frame:
        system = system.without_dampers()
    motion = motion.resampled(system.dt_s)
    v_max = damper_ratings_V(system)
    ag = motion.accel_mps2
    N, n, nd = len(ag), system.n_floors, system.n_dampers
    plant = SimulatedPlant(system)
    controller.reset()
    constant = np.zeros(0) if controller.bare_frame else controller.constant_command
    if constant is not None and len(constant):
        constant = _clamp(np.asarray(constant, dtype=float), v_max, controller.name, 0, system.dt_s)
    if compiled and constant is not None and all(d.is_bouc_wen for d in system.dampers):
        return _checked(_simulate_constant(system, plant, np.asarray(constant, dtype=float), ag, controller.name))
    out = {k: np.zeros((N, n)) for k in ("disp", "vel", "drift", "accel")}
    force = np.zeros((N, nd))
    cmd_hist = np.zeros((N, nd))
    delay = system.command_delay_ticks
    pending = [np.zeros(nd) for _ in range(delay)]  # commands in flight; 0 V before the first arrives
    bar = _progress(N, f"sim {controller.name}", progress)
    force_sensing = controller if isinstance(controller, ForceSensing) else None
    for k in range(N):
        if bar is not None and k % PROGRESS_TICKS == 0 and k:
            bar.update(PROGRESS_TICKS)
        if constant is not None:
            cmd = constant
        elif delay == 0:
            cmd = None
        else:
            cmd = pending.pop(0)
        accel, drift, f = plant.outputs(cmd)
        out["accel"][k] = accel[0]
        if force_sensing is not None:  # the dampers' load cells, read in the same tick as the accelerometers
            force_sensing.sense_force(f[0])
        if cmd is None:  # zero delay: the command of this tick uses this tick's sensors
            cmd = _clamp(controller.evaluate(accel[0]), v_max, controller.name, k, system.dt_s)
        elif constant is None:
            pending.append(_clamp(controller.evaluate(accel[0]), v_max, controller.name, k, system.dt_s))
        out["disp"][k] = plant.displacement_m[0]
        out["vel"][k] = plant.velocity_mps[0]
        out["drift"][k] = drift[0]
        force[k] = f[0]
        cmd_hist[k] = cmd
        if k + 1 < N:
            plant.advance(ag[k], ag[k + 1], cmd[None, :])
    if bar is not None:
        bar.close()
    return _checked(Response(np.arange(N) * system.dt_s, ag, out["disp"], out["vel"], out["drift"], out["accel"],
                             force, cmd_hist, system.damper_names, controller.name))


def _clamp(cmd: np.ndarray, v_max: np.ndarray, name: str, k: int, dt_s: float) -> np.ndarray:
    """The command as the damper's driver takes it: 0..rating; a NaN/inf command is refused."""
    if not np.all(np.isfinite(cmd)):
        raise UsageError(f"controller {name!r} commanded {np.asarray(cmd).tolist()} V at t = {k * dt_s:.3f} s: not "
                         "finite (the rig would enter its safe state); check its output universe")
    return np.clip(cmd, 0.0, v_max)


def _checked(response: Response) -> Response:
    dt = float(response.t_s[1] - response.t_s[0]) if len(response.t_s) > 1 else 0.0
    for what, values in (("drift", response.drift_m), ("acceleration", response.accel_mps2),
                         ("damper force", response.force_N)):
        _check_finite(response.controller, what, values, dt)
    return response


def _simulate_constant(system: System, plant: SimulatedPlant, cmd_V: np.ndarray, ag: np.ndarray,
                       name: str) -> Response:
    """simulate() for a constant command: the whole record in run_constant_history."""
    N, n, nd = len(ag), system.n_floors, system.n_dampers
    dm = system.discrete()
    hist = np.zeros((N, 4 * n + nd))
    cmd = np.ascontiguousarray(np.broadcast_to(cmd_V, (nd,)), dtype=float)
    run_constant_history(plant.x[0], plant.dst[0], plant._dpar, plant._story, dm.Ad, dm.Bg0, dm.Bg1, dm.Bf,
                         dm.Ca, dm.Da, ag, cmd, dm.dt_s, plant._nsub, hist)
    cols = [hist[:, i * n:(i + 1) * n].copy() for i in range(4)]
    return Response(np.arange(N) * system.dt_s, ag, cols[0], cols[1], cols[2], cols[3], hist[:, 4 * n:].copy(),
                    np.tile(cmd, (N, 1)), system.damper_names, name)


@dataclass
class PeakStats:
    """Peaks and RMS per floor for a population (P, n) and peak damper force (P, nd)."""

    peak_drift_m: np.ndarray
    rms_drift_m: np.ndarray
    peak_accel_mps2: np.ndarray
    rms_accel_mps2: np.ndarray
    peak_force_N: np.ndarray


def simulate_passive_population(system: System, cmd_V: np.ndarray, motion: GroundMotion,
                                progress: bool = False) -> PeakStats:
    """P constant-voltage runs stepped together in the compiled kernel (cmd_V: (P,) or (P, nd)).

    Bit-identical to simulate() with a Passive controller per member; progress shows a tqdm bar.
    """
    if not all(d.is_bouc_wen for d in system.dampers):
        raise NotImplementedError("the compiled passive path needs Bouc-Wen dampers; use simulate()")
    cmd = np.asarray(cmd_V, dtype=float)
    if cmd.ndim == 1:
        cmd = np.repeat(cmd[:, None], system.n_dampers, axis=1)
    P, n, nd = cmd.shape[0], system.n_floors, system.n_dampers
    check_motion(motion)
    ag = motion.resampled(system.dt_s).accel_mps2
    plant = SimulatedPlant(system, P)
    dm = system.discrete()
    pk_d, ss_d, pk_a, ss_a = (np.zeros((P, n)) for _ in range(4))
    pk_f = np.zeros((P, nd))
    cmd = np.ascontiguousarray(cmd)
    if cmd.shape[1] != nd:
        raise UsageError(f"cmd_V has {cmd.shape[1]} columns but {system.name!r} has {nd} dampers")
    if not np.all(np.isfinite(cmd)):
        raise UsageError("cmd_V has non-finite voltages; the rig would enter its safe state")
    cmd = np.ascontiguousarray(np.clip(cmd, 0.0, damper_ratings_V(system)))  # what the drivers accept
    N = len(ag)
    bar = _progress(N, f"passive x{P}", progress)
    span = N if bar is None else PROGRESS_TICKS
    for k0 in range(0, N, span):
        k1 = min(N, k0 + span)
        run_constant_command_span(plant.x, plant.dst, plant._dpar, plant._story, dm.Ad, dm.Bg0, dm.Bg1,
                                  dm.Bf, dm.Ca, dm.Da, ag, cmd, dm.dt_s, plant._nsub,
                                  pk_d, ss_d, pk_a, ss_a, pk_f, k0, k1)
        if bar is not None:
            bar.update(k1 - k0)
    if bar is not None:
        bar.close()
    return PeakStats(pk_d, np.sqrt(ss_d / N), pk_a, np.sqrt(ss_a / N), pk_f)
