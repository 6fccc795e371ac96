"""The controller-design problem: J1..J4 of a population of FIS controllers on one ground motion.

Every individual is one controller (``population_fis`` layout). On Bouc-Wen dampers each member steps
the whole record in compiled code (``member_kernel.simulate_members``, every core); a system with a
stateless (FIS) damper model takes the per-tick path, the population stepped in lockstep on
``SimulatedPlant(system, population=P)`` (``simulate_fis_population``, accelerometer inputs only). Both
apply the command from tick k + delay on, exactly as ``analysis.simulation.simulate`` runs one
controller (so the GA's J's and a later ``simulate`` of the exported controller agree up to the
output grid), and give the same numbers (tests compare them). J1..J4 are the thesis's (eqs. 16-19, calcpi.m):
max over floors first, then divided by the passive-off (0 V) response to the same motion.
"""

from __future__ import annotations

import sys
import time

import numpy as np
from numba import njit

import sim_plant.plant as plant_module
from analysis.design.member_kernel import KernelSetup, kernel_setup, simulate_members
from analysis.design.population_fis import GA_GRID_POINTS, ControllerLayout, PopulationFIS
from analysis.design.problem import Problem
from analysis.evaluation import raw_measures
from analysis.simulation import simulate_passive_population
from control.observer import ObserverConfig
from core.errors import ConfigError
from core.numba_cache import tie_cache_to_sources
from sim_plant.ground_motion import GroundMotion
from sim_plant.plant import SimulatedPlant, System, member_stats

OBJECTIVE_NAMES = ("J1 peak drift", "J2 peak accel", "J3 RMS drift", "J4 RMS accel")


@njit(cache=True)
def accumulate_stats(drift: np.ndarray, accel: np.ndarray, peak_d: np.ndarray, ss_d: np.ndarray,
                     peak_a: np.ndarray, ss_a: np.ndarray) -> None:
    """Running peaks and sums of squares per rig and floor (no per-tick history is kept)."""
    for p in range(drift.shape[0]):
        member_stats(drift[p], accel[p], peak_d[p], ss_d[p], peak_a[p], ss_a[p])


tie_cache_to_sources((accumulate_stats,), (sys.modules[__name__], plant_module))  # member_stats is inlined


def simulate_fis_population(system: System, pfis: PopulationFIS, ag_mps2: np.ndarray) -> np.ndarray:
    """Raw measures (P, 4): max over floors of peak drift, peak accel, RMS drift, RMS accel.

    Commands follow ``analysis.simulation.simulate``: the command computed from tick k's sensors is
    applied from tick k + command_delay_ticks on, 0 V until the first one arrives.
    """
    P, n, nd = pfis.population, system.n_floors, system.n_dampers
    plant = SimulatedPlant(system, population=P)
    delay = system.command_delay_ticks
    ring = np.zeros((max(delay, 1), P, nd))  # commands in flight
    peak_d, ss_d, peak_a, ss_a = (np.zeros((P, n)) for _ in range(4))
    N = len(ag_mps2)
    for k in range(N):
        if delay == 0:
            accel, drift, _ = plant.outputs(None)
            cmd = pfis.evaluate(accel)
        else:
            slot = k % delay
            cmd = ring[slot].copy()
            accel, drift, _ = plant.outputs(cmd)
            ring[slot] = pfis.evaluate(accel)
        accumulate_stats(drift, accel, peak_d, ss_d, peak_a, ss_a)
        if k + 1 < N:
            plant.advance(ag_mps2[k], ag_mps2[k + 1], cmd)
    return np.column_stack([peak_d.max(1), peak_a.max(1), np.sqrt(ss_d / N).max(1), np.sqrt(ss_a / N).max(1)])


class MemberSimulator:
    """Raw measures of a population on a record: the member kernel where it applies, else the per-tick path."""

    def __init__(self, system: System, layout: ControllerLayout, n_grid: int = GA_GRID_POINTS,
                 observer_config: ObserverConfig | None = None) -> None:
        self.system, self.layout, self.n_grid = system, layout, n_grid
        self.setup: KernelSetup | None = None
        if all(d.is_bouc_wen for d in system.dampers):
            self.setup = kernel_setup(system, layout, n_grid, observer_config)
        elif not layout.is_accel_mamdani:
            raise ConfigError(f"{system.name}: a FIS damper model runs on the per-tick path, which knows only "
                              "floor-acceleration inputs and Mamdani outputs; use a Bouc-Wen system")
        if layout.n_outputs != system.n_dampers:
            raise ConfigError(f"layout has {layout.n_outputs} outputs; {system.name} has {system.n_dampers} dampers")
        if self.setup is None and layout.n_inputs != system.n_floors:
            raise ConfigError(f"layout {layout.n_inputs} in does not fit {system.name} ({system.n_floors} floors)")

    def raw(self, X: np.ndarray, ag_mps2: np.ndarray) -> np.ndarray:
        """(P, 4) max over floors of peak drift, peak accel, RMS drift, RMS accel."""
        if self.setup is not None:
            return simulate_members(self.setup, self.layout, X, ag_mps2)[0]
        return simulate_fis_population(self.system, PopulationFIS(self.layout, X, self.n_grid), ag_mps2)


def passive_off_measures(system: System, motion: GroundMotion) -> tuple[float, float, float, float]:
    """The J denominators: the 0 V response's max-over-floors peak/RMS drift and acceleration."""
    stats = simulate_passive_population(system, np.zeros(1), motion)
    return raw_measures(stats, 0)


class ControllerDesignProblem(Problem):
    """Minimize J1..J4 over the controller chromosome (80 genes MISO, 100 MIMO)."""

    name = "FIS controller design (J1-J4)"

    def __init__(self, system: System, motion: GroundMotion, layout: ControllerLayout | None = None,
                 n_grid: int = GA_GRID_POINTS) -> None:
        self.system = system
        self.layout = layout or ControllerLayout(n_outputs=system.n_dampers)
        self.simulator = MemberSimulator(system, self.layout, n_grid)
        self.motion = motion.resampled(system.dt_s)
        self.n_grid = n_grid
        self.passive_off = passive_off_measures(system, self.motion)
        self.eval_seconds: list[float] = []
        xl, xu = self.layout.bounds()
        super().__init__(self.layout.n_genes, 4, xl, xu)

    @property
    def objective_names(self) -> tuple[str, ...]:
        return OBJECTIVE_NAMES

    def _evaluate(self, X: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        raw = self.simulator.raw(X, self.motion.accel_mps2)
        self.eval_seconds.append(time.perf_counter() - t0)
        return raw / np.asarray(self.passive_off)[None, :]
