"""The software plant: structure + MR dampers stepped together, for one or a population of rigs.

``System`` is what a config under ``configs/systems/`` describes (structure, damper placement and
models, step, holds). ``SimulatedPlant`` steps it: ``outputs()`` gives the sensor view at the current
tick (absolute floor accelerations, drifts, damper forces) and ``advance(ag_k, ag_k1, cmd_V)`` moves
to the next tick with the commands held over the step. The same object runs offline, in the GA
(a population stepped in lockstep) and behind the CAN node, so they cannot disagree.

Dampers are either Bouc-Wen truth models (stepped inside the compiled kernel) or stateless force
models (``StatelessDamper``: a FIS damper model, a measured-force replay), whose forces are computed
in Python and passed to the kernel as external forces.

Constant commands (passive runs, the sweep, the GA's passive references) skip the per-tick Python:
``run_constant_command`` steps a whole population through the record with ``prange`` over members
(peaks and RMS sums only), ``run_constant_history`` one rig with every tick recorded. Both are the
same arithmetic as ``plant_outputs`` + ``plant_advance``, so every path agrees bit for bit.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
from numba import njit, prange

from core.errors import ConfigError
from core.numba_cache import tie_cache_to_sources
from core.paths import config_path, find_config
from core.textfile import read_toml
from sim_plant import mr_damper
from sim_plant.mr_damper import N_STATE, BoucWenParams, bw_advance, bw_force, load_bouc_wen
from sim_plant.structure import DiscreteModel, ShearBuilding, load_structure, structure_from_dict

#: the shipped configs as core.paths finds them (the one resolver; kept here for the modules that import it)
CONFIG_DIR = config_path()


class StatelessDamper(Protocol):
    """A damper force model with no internal state (the thesis's FIS damper models)."""

    @property
    def name(self) -> str: ...  # read only: a frozen dataclass's field satisfies it

    def force_N(self, drift_m: np.ndarray, vel_mps: np.ndarray, cmd_V: np.ndarray) -> np.ndarray:
        """Force on the floor above (N, +x) for arrays of drift, drift velocity and command."""
        ...


@dataclass(frozen=True)
class DamperSlot:
    name: str
    story: int
    model: BoucWenParams | StatelessDamper
    source: str = ""

    @property
    def is_bouc_wen(self) -> bool:
        return isinstance(self.model, BoucWenParams)


@dataclass(frozen=True)
class System:
    """A structure with its dampers, as one configuration (``miso``, ``mimo``, or a file)."""

    name: str
    structure: ShearBuilding
    dampers: tuple[DamperSlot, ...]
    dt_s: float = 0.001
    ground_hold: str = "foh"
    command_delay_ticks: int = 1
    source: str = ""
    _cache: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def n_floors(self) -> int:
        return self.structure.n_floors

    @property
    def n_dampers(self) -> int:
        return len(self.dampers)

    @property
    def damper_names(self) -> tuple[str, ...]:
        return tuple(d.name for d in self.dampers)

    @property
    def stories(self) -> tuple[int, ...]:
        return tuple(d.story for d in self.dampers)

    def discrete(self) -> DiscreteModel:
        """The structure discretized at dt_s with the dampers' influence (computed once)."""
        if "discrete" not in self._cache:
            self._cache["discrete"] = self.structure.discretize(self.dt_s, self.stories, self.ground_hold)
        return self._cache["discrete"]

    def without_dampers(self) -> System:
        """The bare frame (the thesis's 'uncontrolled': braces and dampers removed)."""
        return System(f"{self.name}-bare", self.structure, (), self.dt_s, self.ground_hold,
                      self.command_delay_ticks, self.source)

    def replace(self, **changes: object) -> System:
        data = {k: getattr(self, k) for k in ("name", "structure", "dampers", "dt_s", "ground_hold",
                                              "command_delay_ticks", "source")}
        data.update(changes)
        return System(**data)


def load_damper_model(path: Path) -> BoucWenParams | StatelessDamper:
    """A damper model by file type: ``.toml`` Bouc-Wen truth model, ``.json``/``.fis`` FIS model."""
    if path.suffix == ".toml":
        return load_bouc_wen(path)
    if path.suffix in (".json", ".fis"):
        from fis.damper_model import load_fis_damper  # the FIS engine is only needed for FIS dampers

        return load_fis_damper(path)
    raise ConfigError(f"damper model {path}: unknown file type {path.suffix!r}; use .toml (Bouc-Wen) "
                      "or .json/.fis (FIS damper model)")


def resolve_system_path(name_or_path: str | Path) -> Path:
    p = find_config(name_or_path)
    if p.suffix == ".toml" and p.exists():
        return p
    systems_dir = config_path("systems")
    candidate = systems_dir / f"{name_or_path}.toml"
    if candidate.exists():
        return candidate
    choices = sorted(f.stem for f in systems_dir.glob("*.toml"))
    raise ConfigError(f"unknown config {str(name_or_path)!r}; choose one of {choices} or give a .toml path")


def load_system(name_or_path: str | Path, damper_models: dict[str, str] | None = None) -> System:
    """Read a system config (``miso``, ``mimo`` or a path); damper_models overrides model files by name."""
    path = resolve_system_path(name_or_path)
    data = read_toml(path, "system config")
    known = {"name", "structure", "dt_s", "ground_hold", "command_delay_ticks", "dampers", "description"}
    unknown = set(data) - known
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {sorted(unknown)}; known keys: {sorted(known)}")
    if "structure" not in data:
        raise ConfigError(f"{path}: missing key 'structure' (path to a structure TOML, or a [structure] table)")
    if isinstance(data["structure"], dict):  # inline, as `quakeloop identify --out` writes it
        structure = structure_from_dict(data["structure"], f"{path} [structure]")
    elif isinstance(data["structure"], str):
        structure = load_structure((path.parent / data["structure"]).resolve())
    else:
        raise ConfigError(f"{path}: structure must be a path to a structure TOML or a [structure] table")
    dampers = []
    for i, entry in enumerate(data.get("dampers", [])):
        for key in ("name", "story", "model"):
            if key not in entry:
                raise ConfigError(f"{path}: dampers[{i}] is missing key {key!r}")
        model_file = (damper_models or {}).get(entry["name"], entry["model"])
        model_path = Path(model_file) if Path(model_file).is_absolute() else (path.parent / model_file)
        story = entry["story"]
        if not isinstance(story, int) or not 1 <= story <= structure.n_floors:
            raise ConfigError(f"{path}: dampers[{i}].story={story!r} must be an integer 1..{structure.n_floors}")
        dampers.append(DamperSlot(str(entry["name"]), story, load_damper_model(model_path.resolve()),
                                  str(model_path)))
    dt = float(data.get("dt_s", 0.001))
    if not 0 < dt <= 0.02:
        raise ConfigError(f"{path}: dt_s={dt} must be in (0, 0.02] s")
    delay = data.get("command_delay_ticks", 1)
    if not isinstance(delay, int) or delay < 0:
        raise ConfigError(f"{path}: command_delay_ticks={delay!r} must be a non-negative integer")
    return System(str(data.get("name", path.stem)), structure, tuple(dampers), dt,
                  str(data.get("ground_hold", "foh")), delay, str(path))


# ----------------------------------------------------------------------------------------------
# Kernels. x: (P, 2n) structure states; dst: (P, nd, 3) Bouc-Wen states; dpar: (nd, N_PARAMS);
# story: (nd,) 1-based; bw_mask: (nd,) 1 for Bouc-Wen, 0 for external force.


@njit(cache=True, inline="always")
def _drift(x: np.ndarray, p: int, s: int, n: int) -> tuple[float, float]:
    if s >= 2:
        return x[p, s - 1] - x[p, s - 2], x[p, n + s - 1] - x[p, n + s - 2]
    return x[p, 0], x[p, n]


@njit(cache=True, inline="always")
def linear_step(Ad: np.ndarray, Bg0: np.ndarray, Bg1: np.ndarray, Bf: np.ndarray, x: np.ndarray, g0: float, g1: float,
                u: np.ndarray, out: np.ndarray) -> None:
    """out = Ad x + Bg0 g0 + Bg1 g1 + Bf u: the structure's exact discrete step (ground ramp g0 -> g1, inputs u held).

    The one state update of every compiled path (the plant, the GA's member kernel, the diagnosis's
    variants), summed in one order so that paths which should agree bit for bit do.
    """
    for r in range(out.shape[0]):
        acc = Bg0[r] * g0 + Bg1[r] * g1
        for c in range(x.shape[0]):
            acc += Ad[r, c] * x[c]
        for j in range(u.shape[0]):
            acc += Bf[r, j] * u[j]
        out[r] = acc


@njit(cache=True, inline="always")
def linear_output(Ca: np.ndarray, Da: np.ndarray, x: np.ndarray, u: np.ndarray, i: int) -> float:
    """Row i of y = Ca x + Da u: floor i's absolute acceleration from the states and the inputs."""
    acc = 0.0
    for c in range(x.shape[0]):
        acc += Ca[i, c] * x[c]
    for j in range(u.shape[0]):
        acc += Da[i, j] * u[j]
    return acc


@njit(cache=True)
def plant_outputs(x: np.ndarray, dst: np.ndarray, dpar: np.ndarray, story: np.ndarray, bw_mask: np.ndarray,
                  f_ext: np.ndarray, Ca: np.ndarray, Da: np.ndarray, f_out: np.ndarray, a_out: np.ndarray,
                  d_out: np.ndarray) -> None:
    """Forces, absolute accelerations and drifts at the current tick (writes f_out, a_out, d_out)."""
    P, ns = x.shape
    n = ns // 2
    nd = story.shape[0]
    for p in range(P):
        for j in range(nd):
            if bw_mask[j]:
                dr, dv = _drift(x, p, story[j], n)
                f_out[p, j] = bw_force(dst[p, j], dpar[j], dr * 100.0, dv * 100.0)
            else:
                f_out[p, j] = f_ext[p, j]
        for i in range(n):
            a_out[p, i] = linear_output(Ca, Da, x[p], f_out[p], i)
            d_out[p, i] = x[p, i] - x[p, i - 1] if i >= 1 else x[p, 0]


@njit(cache=True)
def plant_advance(x: np.ndarray, dst: np.ndarray, dpar: np.ndarray, story: np.ndarray, bw_mask: np.ndarray,
                  f: np.ndarray, Ad: np.ndarray, Bg0: np.ndarray, Bg1: np.ndarray, Bf: np.ndarray, ag0: float,
                  ag1: float, cmd: np.ndarray, dt: float, nsub: np.ndarray, work: np.ndarray) -> None:
    """Structure to the next tick with forces f held, then the Bouc-Wen states over the same step."""
    P, ns = x.shape
    n = ns // 2
    nd = story.shape[0]
    for p in range(P):
        linear_step(Ad, Bg0, Bg1, Bf, x[p], ag0, ag1, f[p], work)
        for j in range(nd):
            if bw_mask[j]:
                d0, v0 = _drift(x, p, story[j], n)
                s = story[j]
                if s >= 2:
                    d1, v1 = work[s - 1] - work[s - 2], work[n + s - 1] - work[n + s - 2]
                else:
                    d1, v1 = work[0], work[n]
                bw_advance(dst[p, j], dpar[j], d0 * 100.0, v0 * 100.0, d1 * 100.0, v1 * 100.0,
                           cmd[p, j], dt, nsub[j])
        for r in range(ns):
            x[p, r] = work[r]


@njit(cache=True, inline="always")
def member_sense(x: np.ndarray, dst: np.ndarray, dpar: np.ndarray, story: np.ndarray, Ca: np.ndarray, Da: np.ndarray,
                 f: np.ndarray, a: np.ndarray, d: np.ndarray) -> None:
    """One rig's damper forces f, absolute floor accelerations a and drifts d at the current tick.

    x (2n,), dst (nd, 3): one member's states, every damper Bouc-Wen. The one sensing step of every
    compiled whole-record path (the passive runs here, the GA's member kernel), so they cannot disagree.
    """
    ns = x.shape[0]
    n = ns // 2
    nd = story.shape[0]
    for j in range(nd):
        s = story[j]
        if s >= 2:
            dr, dv = x[s - 1] - x[s - 2], x[n + s - 1] - x[n + s - 2]
        else:
            dr, dv = x[0], x[n]
        f[j] = bw_force(dst[j], dpar[j], dr * 100.0, dv * 100.0)
    for i in range(n):
        a[i] = linear_output(Ca, Da, x, f, i)
        d[i] = x[i] - x[i - 1] if i >= 1 else x[0]


@njit(cache=True, inline="always")
def member_advance(x: np.ndarray, dst: np.ndarray, dpar: np.ndarray, story: np.ndarray, Ad: np.ndarray, Bg0: np.ndarray,
                   Bg1: np.ndarray, Bf: np.ndarray, f: np.ndarray, ag0: float, ag1: float, cmd: np.ndarray, dt: float,
                   nsub: np.ndarray, work: np.ndarray) -> None:
    """One rig to the next tick: the structure with forces f held, then its Bouc-Wen states at commands cmd."""
    ns = x.shape[0]
    n = ns // 2
    nd = story.shape[0]
    linear_step(Ad, Bg0, Bg1, Bf, x, ag0, ag1, f, work)
    for j in range(nd):
        s = story[j]
        if s >= 2:
            d0, v0 = x[s - 1] - x[s - 2], x[n + s - 1] - x[n + s - 2]
            d1, v1 = work[s - 1] - work[s - 2], work[n + s - 1] - work[n + s - 2]
        else:
            d0, v0, d1, v1 = x[0], x[n], work[0], work[n]
        bw_advance(dst[j], dpar[j], d0 * 100.0, v0 * 100.0, d1 * 100.0, v1 * 100.0, cmd[j], dt, nsub[j])
    for r in range(ns):
        x[r] = work[r]


@njit(cache=True, inline="always")
def member_stats(d: np.ndarray, a: np.ndarray, peak_drift: np.ndarray, sumsq_drift: np.ndarray, peak_acc: np.ndarray,
                 sumsq_acc: np.ndarray) -> None:
    """One rig's running peaks and sums of squares of drift and acceleration per floor (the J statistics)."""
    for i in range(d.shape[0]):
        ad = abs(d[i])
        if ad > peak_drift[i]:
            peak_drift[i] = ad
        sumsq_drift[i] += d[i] * d[i]
        aa = abs(a[i])
        if aa > peak_acc[i]:
            peak_acc[i] = aa
        sumsq_acc[i] += a[i] * a[i]


@njit(cache=True)
def _run_one_constant(x: np.ndarray, dst: np.ndarray, dpar: np.ndarray, story: np.ndarray, Ad: np.ndarray,
                      Bg0: np.ndarray, Bg1: np.ndarray, Bf: np.ndarray, Ca: np.ndarray, Da: np.ndarray, ag: np.ndarray,
                      cmd: np.ndarray, dt: float, nsub: np.ndarray, peak_drift: np.ndarray, sumsq_drift: np.ndarray,
                      peak_acc: np.ndarray, sumsq_acc: np.ndarray, peak_force: np.ndarray, k_start: int, k_stop: int,
                      hist: np.ndarray) -> None:
    """One member of run_constant_command over ticks k_start..k_stop-1 (1-D views of the population arrays).

    Same arithmetic, in the same order, as plant_outputs + plant_advance, so the compiled passive
    path and the per-tick path agree bit for bit (tests/unit/test_simulation.py checks it).
    hist (N, 4n + nd) records [disp, vel, drift, accel, force] per tick when it has rows.
    """
    ns = x.shape[0]
    n = ns // 2
    nd = story.shape[0]
    f = np.zeros(nd)
    a = np.zeros(n)
    d = np.zeros(n)
    work = np.zeros(ns)
    N = ag.shape[0]
    record = hist.shape[0] > 0
    for k in range(k_start, k_stop):
        if record:
            for c in range(ns):
                hist[k, c] = x[c]
        member_sense(x, dst, dpar, story, Ca, Da, f, a, d)
        for j in range(nd):
            af = abs(f[j])
            if af > peak_force[j]:
                peak_force[j] = af
            if record:
                hist[k, 4 * n + j] = f[j]
        member_stats(d, a, peak_drift, sumsq_drift, peak_acc, sumsq_acc)
        if record:
            for i in range(n):
                hist[k, 2 * n + i] = d[i]
                hist[k, 3 * n + i] = a[i]
        if k + 1 == N:
            break
        member_advance(x, dst, dpar, story, Ad, Bg0, Bg1, Bf, f, ag[k], ag[k + 1], cmd, dt, nsub, work)


@njit(cache=True, parallel=True)
def run_constant_command_span(x: np.ndarray, dst: np.ndarray, dpar: np.ndarray, story: np.ndarray, Ad: np.ndarray,
                              Bg0: np.ndarray, Bg1: np.ndarray, Bf: np.ndarray, Ca: np.ndarray, Da: np.ndarray,
                              ag: np.ndarray, cmd: np.ndarray, dt: float, nsub: np.ndarray, peak_drift: np.ndarray,
                              sumsq_drift: np.ndarray, peak_acc: np.ndarray, sumsq_acc: np.ndarray,
                              peak_force: np.ndarray, k_start: int, k_stop: int) -> None:
    """Ticks k_start..k_stop-1 of run_constant_command (lets a caller show progress between spans).

    Members are independent, so each runs its span in its own cache-resident loop and the
    population is spread over the cores with prange; results do not depend on the thread count.
    """
    P = x.shape[0]
    no_hist = np.zeros((0, 0))
    for p in prange(P):
        _run_one_constant(x[p], dst[p], dpar, story, Ad, Bg0, Bg1, Bf, Ca, Da, ag, cmd[p], dt, nsub,
                          peak_drift[p], sumsq_drift[p], peak_acc[p], sumsq_acc[p], peak_force[p],
                          k_start, k_stop, no_hist)


@njit(cache=True)
def run_constant_history(x: np.ndarray, dst: np.ndarray, dpar: np.ndarray, story: np.ndarray, Ad: np.ndarray,
                         Bg0: np.ndarray, Bg1: np.ndarray, Bf: np.ndarray, Ca: np.ndarray, Da: np.ndarray,
                         ag: np.ndarray, cmd: np.ndarray, dt: float, nsub: np.ndarray, hist: np.ndarray) -> None:
    """One rig (x: (2n,), dst: (nd, 3), cmd: (nd,)) over the whole record at constant commands,
    recording every tick into hist (N, 4n + nd): [disp, vel, drift, accel, force] (simulate()'s fast path).
    """
    n, nd = x.shape[0] // 2, story.shape[0]
    peaks = np.zeros((5, max(n, nd)))
    _run_one_constant(x, dst, dpar, story, Ad, Bg0, Bg1, Bf, Ca, Da, ag, cmd, dt, nsub, peaks[0, :n], peaks[1, :n],
                      peaks[2, :n], peaks[3, :n], peaks[4, :nd], 0, ag.shape[0], hist)


@njit(cache=True)
def run_constant_command(x: np.ndarray, dst: np.ndarray, dpar: np.ndarray, story: np.ndarray, Ad: np.ndarray,
                         Bg0: np.ndarray, Bg1: np.ndarray, Bf: np.ndarray, Ca: np.ndarray, Da: np.ndarray,
                         ag: np.ndarray, cmd: np.ndarray, dt: float, nsub: np.ndarray, peak_drift: np.ndarray,
                         sumsq_drift: np.ndarray, peak_acc: np.ndarray, sumsq_acc: np.ndarray,
                         peak_force: np.ndarray) -> None:
    """Whole record at constant commands (passive), all dampers Bouc-Wen; accumulates peaks and RMS sums.

    The GA's and the sweep's fast path: no per-tick Python, a population stepped on all cores.
    """
    run_constant_command_span(x, dst, dpar, story, Ad, Bg0, Bg1, Bf, Ca, Da, ag, cmd, dt, nsub,
                              peak_drift, sumsq_drift, peak_acc, sumsq_acc, peak_force, 0, ag.shape[0])


KERNELS = (linear_step, linear_output, plant_outputs, plant_advance, member_sense, member_advance, member_stats,
           _run_one_constant, run_constant_command_span, run_constant_command, run_constant_history)
KERNEL_SOURCES = (sys.modules[__name__], mr_damper)
tie_cache_to_sources(KERNELS, KERNEL_SOURCES)  # the damper step is inlined: its edits recompile too


class SimulatedPlant:
    """``population`` copies of a System stepped in lockstep (population=1 for a single rig)."""

    def __init__(self, system: System, population: int = 1) -> None:
        self.system = system
        self.population = population
        dm = system.discrete()
        self._dm = dm
        nd = system.n_dampers
        self._story = np.array(system.stories, dtype=np.int64)
        self._bw_mask = np.array([d.is_bouc_wen for d in system.dampers], dtype=np.uint8)
        self._dpar = np.zeros((nd, 19))
        self._nsub = np.ones(nd, dtype=np.int64)
        for j, slot in enumerate(system.dampers):
            if isinstance(slot.model, BoucWenParams):  # slot.is_bouc_wen, in a form that types slot.model
                self._dpar[j] = slot.model.packed()
                self._nsub[j] = slot.model.substeps
        n = system.n_floors
        self.x = np.zeros((population, 2 * n))
        self.dst = np.zeros((population, nd, N_STATE))
        self.force_N = np.zeros((population, nd))
        self.accel_mps2 = np.zeros((population, n))
        self.drift_m = np.zeros((population, n))
        self._fext = np.zeros((population, nd))
        self._work = np.zeros(2 * n)
        self._cmd = np.zeros((population, nd))

    def reset(self) -> None:
        self.x[:] = 0.0
        self.dst[:] = 0.0

    def outputs(self, cmd_V: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(accel_mps2, drift_m, force_N) at the current tick, each (population, ...); views, copy to keep.

        cmd_V is the command held over the coming step: stateless dampers (FIS) read it as their
        voltage input; Bouc-Wen dampers ignore it here (their voltage is internal state).
        """
        mask = self._bw_mask
        if not mask.all():
            cmd = self._cmd if cmd_V is None else np.broadcast_to(cmd_V, self._cmd.shape)
            n = self.system.n_floors
            for j, slot in enumerate(self.system.dampers):
                if not isinstance(slot.model, BoucWenParams):  # not slot.is_bouc_wen: a stateless model
                    s = slot.story
                    lo_d = self.x[:, s - 2] if s >= 2 else 0.0
                    lo_v = self.x[:, n + s - 2] if s >= 2 else 0.0
                    self._fext[:, j] = slot.model.force_N(self.x[:, s - 1] - lo_d,
                                                          self.x[:, n + s - 1] - lo_v, cmd[:, j])
        dm = self._dm
        plant_outputs(self.x, self.dst, self._dpar, self._story, mask, self._fext, dm.Ca, dm.Da,
                      self.force_N, self.accel_mps2, self.drift_m)
        return self.accel_mps2, self.drift_m, self.force_N

    def advance(self, ag_k: float, ag_k1: float, cmd_V: np.ndarray) -> None:
        """Step to the next tick: ground acceleration ag_k -> ag_k1 (m/s^2), commands held (V)."""
        self._cmd[:] = cmd_V
        dm = self._dm
        plant_advance(self.x, self.dst, self._dpar, self._story, self._bw_mask, self.force_N, dm.Ad,
                      dm.Bg0, dm.Bg1, dm.Bf, float(ag_k), float(ag_k1), self._cmd, dm.dt_s, self._nsub,
                      self._work)

    @property
    def displacement_m(self) -> np.ndarray:
        return self.x[:, : self.system.n_floors]

    @property
    def velocity_mps(self) -> np.ndarray:
        return self.x[:, self.system.n_floors:]
