"""Controller design end to end: GA run, compromise pick, validation, export (used by ``quakeloop tune``).

Kept apart from the CLI so tests and notebooks can run a design without argv. The validation step
re-simulates the chosen controller with ``analysis.simulation.simulate`` on the system's own step and
the full record, through the deployed evaluator (``fis.controller.FISController`` when the FIS
engine provides it), so the J's reported are the ones the HIL job will see, not the GA's estimate.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from analysis.design import checkpoint
from analysis.design.controller_problem import OBJECTIVE_NAMES
from analysis.design.engines import Engine, SerialEngine
from analysis.design.nsga2 import NSGA2CE, Population, compromise_index
from analysis.design.population_fis import ControllerLayout, PopulationFIS, individual_to_fis
from analysis.design.problem import Problem
from analysis.evaluation import score
from analysis.simulation import simulate
from core.errors import UsageError
from runtime.controllers import Controller, Passive
from sim_plant.ground_motion import GroundMotion
from sim_plant.plant import System


class ChromosomeController(Controller):
    """One chromosome behind the Controller interface, evaluated by the GA's own kernel.

    Lets a design be simulated (and checked against the GA's objectives) without the FIS engine.
    """

    def __init__(self, layout: ControllerLayout, x: np.ndarray, n_grid: int) -> None:
        super().__init__(layout.n_outputs)
        self.name = "GA chromosome"
        self._pfis = PopulationFIS(layout, np.atleast_2d(x), n_grid)
        self._in = np.zeros((1, layout.n_inputs))

    def evaluate(self, accel_mps2: np.ndarray) -> np.ndarray:
        self._in[0] = accel_mps2
        return self._pfis.evaluate(self._in)[0]


@dataclass
class DesignResult:
    """Everything a tuning run produced (arrays are the final population)."""

    population: Population
    chosen: int
    compromise: str
    seconds_total: float
    seconds_per_generation: list[float]
    history: list[np.ndarray] = field(default_factory=list)

    @property
    def chosen_x(self) -> np.ndarray:
        return self.population.X[self.chosen]

    @property
    def chosen_F(self) -> np.ndarray:
        return self.population.F[self.chosen]


def run_design(problem: Problem, pop_size: int, n_gen: int, seed: int | None,
               compromise: str = "minmax", progress: Callable[[NSGA2CE], None] | None = None,
               engine: Engine | None = None, checkpoint_path: Path | None = None, resume_path: Path | None = None,
               fingerprint: dict | None = None, pick: Callable[[Population], int] | None = None,
               **algo_options: Any) -> DesignResult:
    """NSGA-II CE on the problem; the compromise is picked from the final first front.

    engine evaluates each population (default: this process); checkpoint_path is rewritten after
    every generation, resume_path continues a checkpointed run (same options: fingerprint) to the
    same result an uninterrupted run gives. pick overrides the compromise (index into the final
    population, e.g. the most training cases won by a margin).
    """
    algo = NSGA2CE(problem, pop_size=pop_size, n_gen=n_gen, seed=seed, **algo_options)
    fingerprint = fingerprint or {}
    if resume_path is not None:
        checkpoint.restore(algo, resume_path, fingerprint)
    eng = engine or SerialEngine()
    t0 = time.perf_counter()
    per_gen: list[float] = []
    while not algo.done:
        t_gen = time.perf_counter()
        algo.tell(eng.evaluate(problem, algo.ask()))
        per_gen.append(time.perf_counter() - t_gen)
        if checkpoint_path is not None:
            checkpoint.save(algo, checkpoint_path, fingerprint)
        if progress is not None:
            progress(algo)
    total = time.perf_counter() - t0
    pop = algo.pop
    if pop is None:
        raise UsageError("the design produced no population")
    if pick is not None:
        chosen = pick(pop)
    else:
        front = np.flatnonzero(pop.rank == 0)
        chosen = int(front[compromise_index(pop.F[front], compromise)])
    return DesignResult(pop, chosen, compromise if pick is None else "pick", total, per_gen, algo.history)


def deployed_controller(fis_path: Path, system: System) -> Controller | None:
    """The controller the product builds for a written file (the compiled tick's FISController for the
    thesis's form, control.fis_observer.FISObserverController for sources and switches), or None when the
    FIS engine does not provide it."""
    try:
        from control.registry import build_controller
    except ImportError:
        return None
    return build_controller(str(fis_path), system)


def validate(system: System, controller: Controller, motion: GroundMotion) -> dict[str, dict[str, float]]:
    """J1-J4 of the controller and of passive-on (1.2 V), both against passive-off, via simulate()."""
    off = simulate(system, Passive(system.n_dampers, 0.0), motion)
    on = simulate(system, Passive(system.n_dampers, 1.2), motion)
    ctrl = simulate(system, controller, motion)
    out = {}
    for name, resp in (("controller", ctrl), ("passive_on", on)):
        s = score(resp, off)
        out[name] = {"J1": s.J1, "J2": s.J2, "J3": s.J3, "J4": s.J4}
    return out


def passive_on_peaks(system: System, motions: list[GroundMotion], v_on: float = 1.2) -> dict[str, float]:
    """Largest |response| of passive-on over the motions, per source: the universes of non-acceleration inputs.

    Passive-on is the response the controller must beat, so its range covers what a good controller sees;
    larger excursions saturate at the universe's ends, as the thesis's accelerations do.
    """
    peaks: dict[str, float] = {}
    n = system.n_floors
    for m in motions:
        r = simulate(system, Passive(system.n_dampers, v_on), m)
        vel_below = np.hstack([np.zeros((len(r.vel_mps), 1)), r.vel_mps[:, :-1]])
        values = {**{f"accel:{i + 1}": np.abs(r.accel_mps2[:, i]).max() for i in range(n)},
                  **{f"drift:{i + 1}": np.abs(r.drift_m[:, i]).max() for i in range(n)},
                  **{f"drift_vel:{i + 1}": np.abs(r.vel_mps[:, i] - vel_below[:, i]).max() for i in range(n)},
                  **{f"force:{name}": np.abs(r.force_N[:, j]).max() for j, name in enumerate(system.damper_names)}}
        for k, v in values.items():
            peaks[k] = max(peaks.get(k, 0.0), float(v))
    if any(not v > 0 for v in peaks.values()):
        raise UsageError("the training motions leave an input at rest under passive-on; its universe would be "
                         "empty (give longer or stronger training motions)")
    return peaks


def validate_with_kernel(system: System, layout: ControllerLayout, x: np.ndarray, n_grid: int,
                         motion: GroundMotion) -> dict[str, dict[str, float]]:
    """validate() for a form the FIS engine does not run: the member kernel on the system's own step."""
    from analysis.design.controller_problem import MemberSimulator, passive_off_measures

    motion = motion.resampled(system.dt_s)
    off = np.asarray(passive_off_measures(system, motion))
    on = simulate(system, Passive(system.n_dampers, 1.2), motion)
    raw_on = np.array([on.peak_drift_m().max(), on.peak_accel_mps2().max(), on.rms_drift_m().max(),
                       on.rms_accel_mps2().max()])
    raw = MemberSimulator(system, layout, n_grid).raw(np.atleast_2d(x), motion.accel_mps2)[0]
    return {name: dict(zip(("J1", "J2", "J3", "J4"), (float(v) for v in values / off), strict=True))
            for name, values in (("controller", raw), ("passive_on", raw_on))}


def write_fis_json(layout: ControllerLayout, x: np.ndarray, path: Path, description: str,
                   damper_names: tuple[str, ...] = ()) -> Path:
    """Export a chromosome as a fis.model FIS through the FIS engine's JSON writer."""
    fis = individual_to_fis(layout, x, name=path.name.split(".")[0], description=description,
                            damper_names=damper_names)
    from fis.json_format import save_json

    if path.suffix != ".json":
        raise UsageError(f"--out {path}: the design is written as quakeloop FIS JSON; use a .json name")
    path.parent.mkdir(parents=True, exist_ok=True)
    save_json(fis, path)
    return path


def objective_table(F: np.ndarray) -> dict[str, float]:
    return {name.split()[0]: float(v) for name, v in zip(OBJECTIVE_NAMES, F, strict=True)}
