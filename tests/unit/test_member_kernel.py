"""The GA's whole-member kernel against the per-tick path and against a numpy controller written here.

Oracles: (1) ``simulate_fis_population`` (the population stepped tick by tick through ``SimulatedPlant``,
``population_fis_eval`` per tick) for the accelerometer-only Mamdani form, MISO and MIMO; (2) for the new
inputs and outputs, ``analysis.simulation.simulate`` of ``NumpyFormController`` below: its own FIS
arithmetic (numpy, no numba), the spec's observer (``control.observer.FloorAccelObserver``) and the
measured forces through ``sense_force``, stepped by the per-tick plant.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pytest

from analysis.design.controller_problem import simulate_fis_population
from analysis.design.member_kernel import kernel_setup, parse_source, simulate_members
from analysis.design.population_fis import ControllerLayout, PopulationFIS
from analysis.simulation import simulate
from control.observer import FloorAccelObserver
from core.errors import ConfigError
from runtime.controllers import Controller
from sim_plant.ground_motion import GroundMotion, artificial_earthquake
from sim_plant.plant import System, load_system


def _population(layout: ControllerLayout, n: int, seed: int) -> np.ndarray:
    xl, xu = layout.bounds()
    return xl + np.random.default_rng(seed).random((n, layout.n_genes)) * (xu - xl)


def _quake(seconds: float, pga_gal: float = 200.0, seed: int = 11) -> GroundMotion:
    return artificial_earthquake(dt_s=0.001, seed=seed, duration_s=seconds).scaled_to(pga_gal)


@pytest.mark.parametrize("config", ["miso", "mimo"])
def test_kernel_equals_the_per_tick_population_path(config: str) -> None:
    system = load_system(config)
    layout = ControllerLayout(n_outputs=system.n_dampers, input_range=(-4.0, 4.0))
    X = _population(layout, 6, seed=len(config))
    ag = _quake(4.0).accel_mps2
    reference = simulate_fis_population(system, PopulationFIS(layout, X), ag)
    raw, _ = simulate_members(kernel_setup(system, layout, 101), layout, X, ag)
    assert np.all(reference > 0)
    np.testing.assert_allclose(raw, reference, rtol=1e-12, atol=0)


def test_a_member_does_not_depend_on_its_population() -> None:
    system = load_system("mimo")
    layout = ControllerLayout(n_outputs=2, sources=("drift_vel:1", "force:B", "accel:3"),
                              input_ranges=((-0.1, 0.1), (-5e3, 5e3), (-4.0, 4.0)), output_form="sugeno", switch=True)
    X = _population(layout, 5, seed=3)
    setup = kernel_setup(system, layout, 101)
    ag = _quake(2.0).accel_mps2
    together, _ = simulate_members(setup, layout, X, ag)
    alone, _ = simulate_members(setup, layout, X[3:4], ag)
    assert np.array_equal(together[3], alone[0])


class NumpyFormController(Controller):
    """One chromosome of any form, evaluated with numpy: Gaussian antecedents, min AND, then a centroid
    of the max of min-clipped output MFs on a fine grid, or a weighted average of constants; a switch."""

    def __init__(self, system: System, layout: ControllerLayout, x: np.ndarray, n_grid: int = 101) -> None:
        super().__init__(layout.n_outputs)
        self.layout = layout
        self.params = layout.decode(x)[0]
        self.thr = layout.thresholds(x)[0]
        self.observer = FloorAccelObserver(system)
        self.force = np.zeros(system.n_dampers)
        self.names = system.damper_names
        self.y = np.linspace(*layout.output_range, n_grid)
        w = np.full(n_grid, self.y[1] - self.y[0])
        w[[0, -1]] *= 0.5
        self.w = w
        self.n = system.n_floors

    def reset(self) -> None:
        self.observer.reset()
        self.force[:] = 0.0

    def sense_force(self, force_N: np.ndarray) -> None:
        self.force[:] = force_N

    def _feature(self, source: str, accel: np.ndarray, x_hat: np.ndarray) -> float:
        kind, _, arg = source.partition(":")
        if kind == "force":
            return float(self.force[self.names.index(arg)])
        s = int(arg)
        if kind == "accel":
            return float(accel[s - 1])
        v = x_hat[: self.n] if kind == "drift" else x_hat[self.n:]
        return float(v[s - 1] - (v[s - 2] if s >= 2 else 0.0))

    def evaluate(self, accel_mps2: np.ndarray) -> np.ndarray:
        x_hat = self.observer.update(np.asarray(accel_mps2, dtype=float), self.force).copy()
        lay, p = self.layout, self.params
        xs = np.array([np.clip(self._feature(s, accel_mps2, x_hat), lo, hi)
                       for s, (lo, hi) in zip(lay.input_sources, lay.ranges, strict=True)])
        mu = np.exp(-((xs[None, :] - p[:, : lay.n_inputs, 0]) ** 2) / (2 * p[:, : lay.n_inputs, 1] ** 2))
        fire = mu.min(axis=1)
        lo, hi = lay.output_range
        for o in range(lay.n_outputs):
            c, s = p[:, lay.n_inputs + o, 0], p[:, lay.n_inputs + o, 1]
            if lay.output_form == "sugeno":
                val = float(fire @ c / fire.sum()) if fire.sum() > 0 else 0.5 * (lo + hi)
            else:
                out_mf = np.exp(-((self.y[None, :] - c[:, None]) ** 2) / (2 * s[:, None] ** 2))
                agg = np.minimum(fire[:, None], out_mf).max(axis=0)
                den = float(self.w @ agg)
                val = float((self.w * self.y) @ agg / den) if den > 0 else 0.5 * (lo + hi)
            if lay.switch:
                val = hi if val >= self.thr[o] else lo
            self._out[o] = val
        return self._out


FORMS = [
    ("miso", ("drift_vel:1", "force:A", "accel:1"), "mamdani", False),
    ("miso", ("drift:1", "drift_vel:1", "force:A"), "sugeno", True),
    ("mimo", ("drift_vel:1", "drift_vel:3", "force:A", "force:B"), "mamdani", True),
    ("mimo", ("accel:1", "drift:2", "accel:3"), "sugeno", False),
]


@pytest.mark.parametrize(("config", "sources", "form", "switch"), FORMS)
def test_kernel_commands_equal_the_numpy_controller(config: str, sources: tuple[str, ...], form: str,
                                                   switch: bool) -> None:
    system = load_system(config)
    width = {"accel": 4.0, "drift": 0.01, "drift_vel": 0.2, "force": 8e3}
    ranges = tuple((-width[s.split(":")[0]], width[s.split(":")[0]]) for s in sources)
    layout = ControllerLayout(n_inputs=len(sources), n_outputs=system.n_dampers, sources=sources,
                              input_ranges=ranges, output_form=form, switch=switch)
    X = _population(layout, 3, seed=len(sources) + switch)
    motion = _quake(1.5)
    raw, trace = simulate_members(kernel_setup(system, layout, 101), layout, X, motion.accel_mps2, trace=True)
    for m in range(len(X)):
        resp = simulate(system, NumpyFormController(system, layout, X[m]), motion)
        delay = system.command_delay_ticks
        # the command computed at tick k acts over the step after tick k + delay
        np.testing.assert_allclose(trace[m, :-delay], resp.cmd_V[delay:], rtol=0, atol=1e-9)
        ref = np.array([resp.peak_drift_m().max(), resp.peak_accel_mps2().max(), resp.rms_drift_m().max(),
                        resp.rms_accel_mps2().max()])
        np.testing.assert_allclose(raw[m], ref, rtol=1e-9)
    assert np.ptp(trace) > 0.05  # commands that move, not a constant both sides agree on
    if switch:
        assert set(np.unique(trace)) == {0.0, 1.2}


def test_source_errors_name_the_source_and_the_fix() -> None:
    miso = load_system("miso")
    assert parse_source("force:A", miso) == (3, 0)
    assert parse_source("drift_vel:3", miso) == (2, 2)
    for bad, match in (("velocity:1", "use accel:N"), ("accel:4", "floors 1..3"), ("drift:0", "stories 1..3"),
                       ("force:B", "no damper 'B'"), ("accel", "use accel:N")):
        with pytest.raises(ConfigError, match=match):
            parse_source(bad, miso, "--inputs")


def test_switch_adds_one_threshold_gene_per_output() -> None:
    layout = ControllerLayout(n_outputs=2, switch=True)
    assert layout.n_genes == 100 + 2
    xl, xu = layout.bounds()
    assert np.all(xl[-2:] > 0.0) and np.all(xu[-2:] < 1.2)
    assert layout.thresholds(xu).tolist() == [xu[-2:].tolist()]
    assert np.isnan(ControllerLayout().thresholds(np.zeros(80))).all()


@pytest.mark.parametrize(("config", "sources", "form", "switch"), FORMS)
def test_kernel_equals_the_exported_fis_through_the_product_controller(config: str, sources: tuple[str, ...],
                                                                       form: str, switch: bool) -> None:
    """The chromosome exported as FIS JSON and run by control.fis_observer.FISObserverController (the compiled
    single-FIS engine, the product's observer) gives the kernel's commands: the GA designs what ships."""
    from analysis.design.population_fis import individual_to_fis
    from control.fis_observer import FISObserverController
    from fis.json_format import load_json, save_json

    system = load_system(config)
    width = {"accel": 4.0, "drift": 0.01, "drift_vel": 0.2, "force": 8e3}
    ranges = tuple((-width[s.split(":")[0]], width[s.split(":")[0]]) for s in sources)
    layout = ControllerLayout(n_inputs=len(sources), n_outputs=system.n_dampers, sources=sources,
                              input_ranges=ranges, output_form=form, switch=switch)
    X = _population(layout, 2, seed=7 + len(sources))
    motion = _quake(1.5)
    raw, trace = simulate_members(kernel_setup(system, layout, 101), layout, X, motion.accel_mps2, trace=True)
    delay = system.command_delay_ticks
    for m in range(len(X)):
        fis = individual_to_fis(layout, X[m], damper_names=system.damper_names)
        assert [v.source for v in fis.inputs] == list(sources)
        path = Path(tempfile.mkdtemp()) / "design.fis.json"
        save_json(fis, path)
        resp = simulate(system, FISObserverController(load_json(path), system, n_grid=101), motion)
        # the engine's centroid is exact to ~1e-7 of the range (float32 samples): a switch may differ only
        # on a tick whose output sits that close to its threshold
        agree = np.isclose(trace[m, :-delay], resp.cmd_V[delay:], rtol=0, atol=1e-5)
        assert agree.mean() > 0.999, (m, agree.mean())
        ref = np.array([resp.peak_drift_m().max(), resp.peak_accel_mps2().max(), resp.rms_drift_m().max(),
                        resp.rms_accel_mps2().max()])
        np.testing.assert_allclose(raw[m], ref, rtol=1e-4)
