"""The 3-DOF shear building and its exact discretization.

State x = [u; u'] (floor displacements and velocities relative to the ground, m and m/s).
Continuous model (thesis eqs. 5-7): M u'' + C u' + K u = -M 1 ag + L f, where f are damper forces
(N, the force each damper applies to the floor above its story) and L puts +1 on the floor above
and -1 on the floor below (nothing when the story is the first: the ground takes the reaction).

Discretization is exact for the input holds we use: the damper force is held over a step (ZOH,
it is computed at the start of the step) and the ground acceleration is interpolated linearly
between samples (first-order hold), because measured ground motion is a sampled continuous signal
and a ZOH would add half a step of delay that a diagnosis would later "find".

Damping comes in one of two forms, and every consumer (simulation, compiled plant, diagnosis) gets
C from ``damping_matrix()``: Rayleigh (``damping_ratio`` in the two ``rayleigh_modes``), or modal
(``damping_ratios``, one per mode) because a measured frame's modes rarely follow C = a M + b K and
a Rayleigh config of such a frame starts every later comparison from a wrong model.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import cast

import numpy as np
from scipy.linalg import eigh, expm

from core.errors import ConfigError
from core.textfile import read_toml


@dataclass(frozen=True)
class ShearBuilding:
    """Lumped-mass shear building; floors are numbered 1..n from the ground up.

    damping_ratios (one per mode, ascending frequency) selects modal damping; damping_ratio is then
    0 (the Rayleigh form is off).
    """

    masses_kg: tuple[float, ...]
    story_stiffness_N_per_m: tuple[float, ...]
    damping_ratio: float
    rayleigh_modes: tuple[int, int] = (1, 3)
    story_height_m: float = 3.0
    name: str = "shear building"
    damping_ratios: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        n = len(self.masses_kg)
        if n < 1 or len(self.story_stiffness_N_per_m) != n:
            raise ConfigError(
                f"structure: masses_kg has {n} entries but story_stiffness_N_per_m has "
                f"{len(self.story_stiffness_N_per_m)}; give one mass and one stiffness per floor")
        if any(not np.isfinite(m) or m <= 0 for m in self.masses_kg):
            raise ConfigError("structure: every masses_kg entry must be a positive number (kg)")
        if any(not np.isfinite(k) or k <= 0 for k in self.story_stiffness_N_per_m):
            raise ConfigError("structure: every story_stiffness_N_per_m entry must be positive (N/m)")
        if not (0.0 <= self.damping_ratio < 1.0):
            raise ConfigError(f"structure: damping_ratio={self.damping_ratio} must be in [0, 1)")
        lo, hi = self.rayleigh_modes
        if not (1 <= lo <= n and 1 <= hi <= n and lo != hi):
            raise ConfigError(f"structure: rayleigh_modes={list(self.rayleigh_modes)} must be two "
                              f"different modes in 1..{n}")
        if self.damping_ratios is not None:
            self._check_damping_ratios()

    def _check_damping_ratios(self) -> None:
        ratios, n = self.damping_ratios or (), self._n_frame_modes()
        if len(ratios) != n:
            raise ConfigError(f"structure: damping_ratios has {len(ratios)} entries; give one per mode ({n})")
        if any(not np.isfinite(z) or not 0.0 < z < 1.0 for z in ratios):
            raise ConfigError(f"structure: every damping_ratios entry must be in (0, 1), got {list(ratios)}")
        if self.damping_ratio != 0.0:
            raise ConfigError("structure: give damping_ratio (Rayleigh) or damping_ratios (one per mode), "
                              "not both")

    def _n_frame_modes(self) -> int:
        """How many modes damping_ratios describes (the frame's; a subclass may add undamped DOFs)."""
        return self.n_floors

    @property
    def damping_form(self) -> str:
        """'modal' (damping_ratios per mode) or 'rayleigh' (damping_ratio in rayleigh_modes)."""
        return "rayleigh" if self.damping_ratios is None else "modal"

    @property
    def n_floors(self) -> int:
        return len(self.masses_kg)

    def mass_matrix(self) -> np.ndarray:
        return np.diag(np.asarray(self.masses_kg, dtype=float))

    def stiffness_matrix(self) -> np.ndarray:
        k = np.asarray(self.story_stiffness_N_per_m, dtype=float)
        n = len(k)
        K = np.zeros((n, n))
        for i in range(n):
            K[i, i] += k[i]
            if i + 1 < n:
                K[i, i] += k[i + 1]
                K[i, i + 1] = K[i + 1, i] = -k[i + 1]
        return K

    def undamped_modes(self) -> tuple[np.ndarray, np.ndarray]:
        """Natural circular frequencies (rad/s, ascending) and mass-normalized mode shapes."""
        w2, phi = eigh(self.stiffness_matrix(), self.mass_matrix())
        return np.sqrt(w2), phi

    def rayleigh_coefficients(self) -> tuple[float, float]:
        """alpha, beta of C = alpha M + beta K giving damping_ratio in the two chosen modes."""
        if self.damping_ratios is not None:
            raise ConfigError(f"structure {self.name!r} has modal damping (damping_ratios): it has no Rayleigh "
                              "coefficients")
        w, _ = self.undamped_modes()
        wi, wj = w[self.rayleigh_modes[0] - 1], w[self.rayleigh_modes[1] - 1]
        z = self.damping_ratio
        return 2 * z * wi * wj / (wi + wj), 2 * z / (wi + wj)

    def damping_matrix(self) -> np.ndarray:
        if self.damping_ratios is not None:
            # classical damping: Phi^T C Phi = diag(2 zeta_i w_i) with Phi^T M Phi = I
            w, phi = self.undamped_modes()
            M = self.mass_matrix()
            return M @ phi @ np.diag(2 * np.asarray(self.damping_ratios) * w) @ phi.T @ M
        a, b = self.rayleigh_coefficients()
        return a * self.mass_matrix() + b * self.stiffness_matrix()

    def modal_damping_ratios(self) -> np.ndarray:
        if self.damping_ratios is not None:
            return np.asarray(self.damping_ratios, dtype=float)
        a, b = self.rayleigh_coefficients()
        w, _ = self.undamped_modes()
        return a / (2 * w) + b * w / 2

    def influence(self, stories: list[int] | tuple[int, ...]) -> np.ndarray:
        """L (n_floors x n_dampers): a damper in story s pushes floor s (+1) and reacts on floor s-1."""
        L = np.zeros((self.n_floors, len(stories)))
        for j, s in enumerate(stories):
            if not 1 <= s <= self.n_floors:
                raise ConfigError(f"damper story {s} is outside 1..{self.n_floors}")
            L[s - 1, j] = 1.0
            if s >= 2:
                L[s - 2, j] = -1.0
        return L

    def drift_matrix(self) -> np.ndarray:
        """T with drift = T u: story s drift is u_s - u_{s-1} (u_0 = ground = 0)."""
        n = self.n_floors
        return np.eye(n) - np.eye(n, k=-1)

    def continuous(self, stories: list[int] | tuple[int, ...] = ()) -> ContinuousModel:
        n = self.n_floors
        M, K, C = self.mass_matrix(), self.stiffness_matrix(), self.damping_matrix()
        Minv = np.linalg.inv(M)
        A = np.block([[np.zeros((n, n)), np.eye(n)], [-Minv @ K, -Minv @ C]])
        Bg = np.concatenate([np.zeros(n), -np.ones(n)])[:, None]
        L = self.influence(stories)
        Bf = np.vstack([np.zeros((n, len(stories))), Minv @ L])
        # absolute acceleration = u'' + ag = -Minv (C u' + K u) + Minv L f
        Ca = np.hstack([-Minv @ K, -Minv @ C])
        Da = Minv @ L
        return ContinuousModel(A=A, Bg=Bg, Bf=Bf, Ca=Ca, Da=Da, T=self.drift_matrix(), L=L)

    def discretize(self, dt_s: float, stories: list[int] | tuple[int, ...] = (),
                   ground_hold: str = "foh") -> DiscreteModel:
        return self.continuous(stories).discretize(dt_s, ground_hold)

    def with_damping_scaled(self, factor: float) -> ShearBuilding:
        """A copy with every damping ratio times factor, in whichever form the building holds."""
        if self.damping_ratios is not None:
            return self.with_changes(damping_ratios=tuple(z * factor for z in self.damping_ratios))
        return self.with_changes(damping_ratio=self.damping_ratio * factor)

    def with_changes(self, **changes: object) -> ShearBuilding:
        """A copy with some fields replaced (used by system identification and diagnosis)."""
        data = {f: getattr(self, f) for f in self.__dataclass_fields__}
        data.update(changes)
        return ShearBuilding(**data)


@dataclass(frozen=True)
class ContinuousModel:
    A: np.ndarray
    Bg: np.ndarray
    Bf: np.ndarray
    Ca: np.ndarray
    Da: np.ndarray
    T: np.ndarray
    L: np.ndarray

    def discretize(self, dt_s: float, ground_hold: str = "foh") -> DiscreteModel:
        if not dt_s > 0:
            raise ConfigError(f"dt_s={dt_s} must be positive")
        if ground_hold not in ("foh", "zoh"):
            raise ConfigError(f"ground_hold={ground_hold!r}: use 'foh' (default) or 'zoh'")
        ns = self.A.shape[0]
        B = np.hstack([self.Bg, self.Bf])
        nu = B.shape[1]
        # Van Loan block exponential: [[A dt, B dt, 0], [0, 0, I], [0, 0, 0]] ->
        # [[Phi, Gamma0, Gamma1], ...] with Gamma1 = (1/dt) int_0^dt e^{A s} (dt - s) ds B.
        big = np.zeros((ns + 2 * nu, ns + 2 * nu))
        big[:ns, :ns] = self.A * dt_s
        big[:ns, ns:ns + nu] = B * dt_s
        big[ns:ns + nu, ns + nu:] = np.eye(nu)
        E = expm(big)
        Phi = E[:ns, :ns]
        G0 = E[:ns, ns:ns + nu]
        G1 = E[:ns, ns + nu:]
        if ground_hold == "foh":
            Bg0, Bg1 = (G0 - G1)[:, :1], G1[:, :1]
        else:
            Bg0, Bg1 = G0[:, :1], np.zeros((ns, 1))
        return DiscreteModel(dt_s=dt_s, Ad=Phi, Bg0=Bg0[:, 0].copy(), Bg1=Bg1[:, 0].copy(),
                             Bf=G0[:, 1:].copy(), Ca=self.Ca, Da=self.Da, T=self.T,
                             ground_hold=ground_hold)


@dataclass(frozen=True)
class DiscreteModel:
    """x[k+1] = Ad x[k] + Bg0 ag[k] + Bg1 ag[k+1] + Bf f[k]; a_abs[k] = Ca x[k] + Da f[k]."""

    dt_s: float
    Ad: np.ndarray
    Bg0: np.ndarray
    Bg1: np.ndarray
    Bf: np.ndarray
    Ca: np.ndarray
    Da: np.ndarray
    T: np.ndarray
    ground_hold: str = "foh"
    extra: dict = field(default_factory=dict)


def load_structure(path: str | Path) -> ShearBuilding:
    """Read a structure TOML (see configs/structures/); errors name the key."""
    path = Path(path)
    return structure_from_dict(read_toml(path, "structure file"), str(path))


def structure_from_dict(data: dict, where: str = "structure") -> ShearBuilding:
    known = {"name", "masses_kg", "story_stiffness_N_per_m", "damping_ratio", "damping_ratios", "rayleigh_modes",
             "story_height_m"}
    unknown = set(data) - known
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)}; known keys: {sorted(known)}")
    for key in ("masses_kg", "story_stiffness_N_per_m"):
        if key not in data:
            raise ConfigError(f"{where}: missing key {key!r}")
    _check_damping_keys(data, where)
    try:
        ratios = data.get("damping_ratios")
        return ShearBuilding(
            masses_kg=tuple(float(m) for m in data["masses_kg"]),
            story_stiffness_N_per_m=tuple(float(k) for k in data["story_stiffness_N_per_m"]),
            damping_ratio=float(data.get("damping_ratio", 0.0)),
            # two modes: ShearBuilding unpacks them, another count is the ValueError below
            rayleigh_modes=cast("tuple[int, int]", tuple(int(i) for i in data.get("rayleigh_modes", (1, 3)))),
            story_height_m=float(data.get("story_height_m", 3.0)),
            name=str(data.get("name", where)),
            damping_ratios=None if ratios is None else tuple(float(z) for z in ratios),
        )
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: a value has the wrong type ({exc}); numbers and lists of numbers"
                          " are expected") from None


def _check_damping_keys(data: dict, where: str) -> None:
    """Exactly one damping form: damping_ratio (Rayleigh) or damping_ratios (a list, one per mode)."""
    has_rayleigh, has_modal = "damping_ratio" in data, "damping_ratios" in data
    if has_rayleigh and has_modal:
        raise ConfigError(f"{where}: give damping_ratio (Rayleigh, with rayleigh_modes) or damping_ratios "
                          "(one per mode), not both")
    if not (has_rayleigh or has_modal):
        raise ConfigError(f"{where}: missing key 'damping_ratio' (Rayleigh) or 'damping_ratios' (one per mode)")
    if has_modal and "rayleigh_modes" in data:
        raise ConfigError(f"{where}: rayleigh_modes only goes with damping_ratio; damping_ratios already gives "
                          "every mode")
    if has_modal and (not isinstance(data["damping_ratios"], list)
                      or len(data["damping_ratios"]) != len(data.get("masses_kg", []))):
        raise ConfigError(f"{where}: damping_ratios must be a list with one ratio per mode "
                          f"({len(data.get('masses_kg', []))} for this structure)")
