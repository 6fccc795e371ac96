"""Damper characterization (thesis section 3): tests RD1/RD2 -> ANFIS damper FIS -> Table 7.

The NCREE test data are not public, so the tests are run on the truth model (``sim_plant.mr_damper``)
exactly as the lab ran them on the dampers: two band-limited random displacement histories RD1 and RD2
(seeded; within +-35 mm and about +-30 cm/s), each at constant voltages 0, 0.2, ..., 1.2 V. The truth
model is driven at a fine step with the exact velocity of the synthesized motion and sampled at the
data rate; the data set's velocity is then *recomputed* from the sampled displacement by the thesis's
4th-order backward difference (eq. 9), as the thesis did with its measured data.

Fit: RD1 concatenated, |x| > 25 mm trimmed, a first-order Sugeno FIS with gbell MFs (2-2-2 by default,
8 rules + seat) trained by ``fis.anfis``; RD2 is the checking set and the validation set.

Error metrics (Spencer et al. 1997, thesis eqs. 10-14): E_t = eps_t / sigma_F, E_x = eps_x / sigma_F,
E_v = eps_v / sigma_F with eps_t^2 = int e^2 dt, eps_x^2 = int e^2 |dx/dt| dt, eps_v^2 = int e^2 |dv/dt| dt,
sigma_F^2 = int (F - mean F)^2 dt. Taken literally eps_x / sigma_F carries the unit sqrt(velocity) and
changes with the unit system (x 3.2 from cm/s to mm/s), so here each weight is divided by its mean over
the record, |dx/dt| / mean|dx/dt|: E_x is then the error with the high-velocity parts weighted up, on the
same dimensionless scale as E_t (a uniform error gives E_x = E_v = E_t). Integrals by the trapezoid rule.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType

import numpy as np

from analysis.damper_data import DamperTest, velocity_backward_4th
from core.errors import DataError, UsageError
from fis.anfis import AnfisModel, Seat, TrainingHistory, grid_init, train
from sim_plant.mr_damper import BoucWenParams, bw_prescribed

VOLTAGES_V = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0, 1.2)
INPUT_NAMES = ("disp_mm", "vel_cms", "cmd_V")


@dataclass(frozen=True)
class RandomDisplacement:
    """A band-limited random displacement history: a sum of sines with random phases, tapered ends.

    The amplitude spectrum falls as f^-slope inside [f_lo, f_hi]; the record is scaled so that its
    peak displacement is ``peak_mm`` or its peak velocity is ``peak_vel_cms``, whichever binds first.
    """

    seed: int
    duration_s: float = 40.0
    band_hz: tuple[float, float] = (0.1, 2.5)
    slope: float = 0.5
    peak_mm: float = 35.0
    peak_vel_cms: float = 30.0
    taper_s: float = 2.0
    df_hz: float = 0.01

    def sample(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(displacement mm, velocity cm/s) at times t_s, velocity exact (analytic derivative)."""
        rng = np.random.default_rng(self.seed)
        f = np.arange(self.band_hz[0], self.band_hz[1] + 1e-12, self.df_hz)
        amp = f ** (-self.slope)
        phase = rng.uniform(0.0, 2.0 * np.pi, f.shape[0])
        x = np.zeros_like(t_s)
        xd = np.zeros_like(t_s)
        for fk, ak, pk in zip(f, amp, phase, strict=True):
            w = 2.0 * np.pi * fk
            x += ak * np.sin(w * t_s + pk)
            xd += ak * w * np.cos(w * t_s + pk)
        env, envd = self._envelope(t_s)
        disp = env * x
        vel = envd * x + env * xd  # mm/s
        scale = min(self.peak_mm / np.max(np.abs(disp)), 10.0 * self.peak_vel_cms / np.max(np.abs(vel)))
        return disp * scale, vel * scale / 10.0

    def _envelope(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Raised-cosine ramps at both ends so the test starts and ends at rest (x = v = 0)."""
        T, r = self.duration_s, self.taper_s
        env = np.ones_like(t_s)
        envd = np.zeros_like(t_s)
        for mask, s, sd in (((t_s < r), t_s / r, 1.0 / r), ((t_s > T - r), (T - t_s) / r, -1.0 / r)):
            env[mask] = 0.5 - 0.5 * np.cos(np.pi * s[mask])
            envd[mask] = 0.5 * np.pi * np.sin(np.pi * s[mask]) * sd
        return env, envd


#: the thesis's two histories; RD2 differs in seed and spectrum so it is a real validation. RD1 reaches
#: 34.7 mm and 30.0 cm/s, RD2 35.0 mm and 26.5 cm/s (so RD2 stays inside RD1's velocity range)
RD1 = RandomDisplacement(seed=1, band_hz=(0.1, 2.5), slope=0.3)
RD2 = RandomDisplacement(seed=2, band_hz=(0.1, 3.0), slope=0.5)


def run_truth_test(params: BoucWenParams, motion: RandomDisplacement, cmd_V: float, fs_hz: float = 200.0,
                   fine_per_sample: int = 10, name: str = "",
                   _fine: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> DamperTest:
    """One constant-voltage test on the truth model; force is the resisting force (load-cell sign)."""
    if fs_hz <= 0 or fine_per_sample < 1:
        raise UsageError(f"fs_hz={fs_hz}, fine_per_sample={fine_per_sample}: need positive values")
    t_fine, x_mm, v_cms = _fine if _fine is not None else _fine_motion(motion, fs_hz, fine_per_sample)
    dt_fine = float(t_fine[1] - t_fine[0])
    cmd = np.full(t_fine.shape[0], float(cmd_V))
    # bw_prescribed returns the force on the floor above; the lab's load cell reads its negative.
    force_N = -bw_prescribed(params.packed(), x_mm / 10.0, v_cms, cmd, dt_fine, params.substeps)
    t = t_fine[::fine_per_sample]
    disp = x_mm[::fine_per_sample]
    vel = velocity_backward_4th(disp, 1.0 / fs_hz) / 10.0
    return DamperTest(name or f"{cmd_V:.1f} V", t, disp, vel, np.full(t.shape[0], float(cmd_V)),
                      force_N[::fine_per_sample])


def _fine_motion(motion: RandomDisplacement, fs_hz: float, fine_per_sample: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = int(round(motion.duration_s * fs_hz)) + 1
    t_fine = np.arange((n - 1) * fine_per_sample + 1) / (fs_hz * fine_per_sample)
    x_mm, v_cms = motion.sample(t_fine)
    return t_fine, x_mm, v_cms


def run_test_suite(params: BoucWenParams, motion: RandomDisplacement, label: str,
                   voltages: Sequence[float] = VOLTAGES_V, fs_hz: float = 200.0,
                   fine_per_sample: int = 10) -> list[DamperTest]:
    """The thesis's 7 constant-voltage tests of one displacement history (motion synthesized once)."""
    fine = _fine_motion(motion, fs_hz, fine_per_sample)
    return [run_truth_test(params, motion, v, fs_hz, fine_per_sample, f"{label} ({v:.1f} V)", fine)
            for v in voltages]


def stack(tests: Sequence[DamperTest], trim_mm: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate tests into (X (N, 3), force (N,)); drop samples with |x| > trim_mm (thesis: 25 mm)."""
    X = np.vstack([t.inputs() for t in tests])
    y = np.concatenate([t.force_N for t in tests])
    if trim_mm is not None:
        keep = np.abs(X[:, 0]) <= trim_mm
        X, y = X[keep], y[keep]
    if X.shape[0] < 20:
        raise DataError(f"only {X.shape[0]} samples left for training; widen the trim or give longer tests")
    return X, y


def parse_structure(text: str) -> tuple[int, int, int]:
    """'2-2-2' -> (2, 2, 2): MFs on displacement, velocity, voltage."""
    try:
        parts = tuple(int(p) for p in text.split("-"))
    except ValueError:
        parts = ()
    if len(parts) != 3 or min(parts) < 1 or max(parts) > 9:
        raise UsageError(f"--structure {text!r}: give three MF counts 1-9 for disp-vel-volt, e.g. 2-2-2 or 2-4-3")
    return parts


@dataclass
class FitOptions:
    """ANFIS settings for a damper fit (thesis Appendix A values where legible)."""

    structure: tuple[int, int, int] = (2, 2, 2)
    epochs: int = 100
    step_size: float = 0.1
    ss_dec_rate: float = 0.9
    ss_inc_rate: float = 1.1
    seat_fraction: float = 0.02  # seat width a = this x the largest |value| of disp and of velocity
    trim_mm: float | None = 25.0


@dataclass
class FitResult:
    model: AnfisModel
    history: TrainingHistory
    n_train: int
    options: FitOptions = field(default_factory=FitOptions)


def fit_damper(train_tests: Sequence[DamperTest], check_tests: Sequence[DamperTest] | None,
               options: FitOptions, progress: Callable[[int, float, float | None], None] | None = None,
               ) -> FitResult:
    """Train the damper FIS on train_tests (trimmed), keeping the model best on check_tests."""
    X, y = stack(train_tests, options.trim_mm)
    # Universes: symmetric for displacement and velocity (the damper is), the data's span for voltage.
    # The FIS engine clips inputs to them, as the thesis's simulation code clipped to the FIS ranges.
    reach = [float(np.max(np.abs(X[:, i]))) for i in range(2)]
    ranges = [(-reach[0], reach[0]), (-reach[1], reach[1]), (float(np.min(X[:, 2])), float(np.max(X[:, 2])))]
    if not ranges[2][1] > ranges[2][0]:
        raise DataError("the training tests all use one voltage; the FIS needs tests at several voltages")
    seat = Seat((options.seat_fraction * reach[0], options.seat_fraction * reach[1], 0.0))
    model = grid_init(X, options.structure, INPUT_NAMES, ranges, seat, output_name="force_N")
    Xc, yc = stack(check_tests) if check_tests else (None, None)
    best, hist = train(model, X, y, epochs=options.epochs, step_size=options.step_size,
                       ss_dec_rate=options.ss_dec_rate, ss_inc_rate=options.ss_inc_rate, X_check=Xc,
                       y_check=yc, progress=progress)
    return FitResult(best, hist, int(X.shape[0]), options)


def error_metrics(force_exp_N: np.ndarray, force_fis_N: np.ndarray, vel: np.ndarray, dt_s: float
                  ) -> dict[str, float]:
    """E_t, E_x, E_v of one test (Spencer et al. 1997; weights normalized, see the module docstring)."""
    e2 = (force_exp_N - force_fis_N) ** 2
    dev2 = (force_exp_N - np.mean(force_exp_N)) ** 2
    sigma2 = np.trapezoid(dev2, dx=dt_s)
    if not sigma2 > 0:
        raise DataError("the measured force is constant over the test; the error metrics are undefined")
    acc = np.abs(np.gradient(vel, dt_s))
    wx = np.abs(vel) / max(float(np.mean(np.abs(vel))), 1e-300)
    wv = acc / max(float(np.mean(acc)), 1e-300)
    return {"E_t": math.sqrt(np.trapezoid(e2, dx=dt_s) / sigma2),
            "E_x": math.sqrt(np.trapezoid(e2 * wx, dx=dt_s) / sigma2),
            "E_v": math.sqrt(np.trapezoid(e2 * wv, dx=dt_s) / sigma2)}


def predict(model: AnfisModel, test: DamperTest) -> np.ndarray:
    return model.evaluate(test.inputs())


def validate(model: AnfisModel, tests: Sequence[DamperTest]) -> dict:
    """Per-test E_t, E_x, E_v and their averages over the tests (a Table 7 block)."""
    per_test = []
    for test in tests:
        errs = error_metrics(test.force_N, predict(model, test), test.vel_cms, test.dt_s)
        volts = float(np.mean(test.cmd_V))
        per_test.append({"test": test.name, "voltage_V": round(volts, 6), **errs})
    avg = {k: float(np.mean([p[k] for p in per_test])) for k in ("E_t", "E_x", "E_v")}
    return {"validation": avg, "per_test": per_test}


# ----------------------------------------------------------------------------------------------------
# Output: the damper FIS file and the plots


def damper_document(fit: FitResult, name: str, provenance: dict, validation: dict, training: dict) -> dict:
    """quakeloop-fis JSON of the core FIS plus the "damper" object ``fis.damper_model`` reads."""
    from fis.json_format import to_dict

    doc = to_dict(fit.model.to_fis(f"damper_{name}_fis"))
    doc["description"] = (f"ANFIS model of MR damper {name} ({'-'.join(map(str, fit.model.structure))} gbell, "
                          f"first-order Sugeno); inputs disp mm, vel cm/s, volt V; output resisting force N. "
                          "Evaluate through fis.damper_model to apply the seat (exact 0 N at rest).")
    doc["damper"] = {
        "name": name,
        "inputs": {"disp": "mm", "vel": "cm/s", "volt": "V"},
        "output": {"force": "N", "sign": "resisting"},
        "seat": None if fit.model.seat is None else fit.model.seat.to_dict(),
        "structure": list(fit.model.structure),
        "training": {"n_samples": fit.n_train, "trim_mm": fit.options.trim_mm, "epochs": fit.options.epochs,
                     "step_size": fit.options.step_size, "ss_dec_rate": fit.options.ss_dec_rate,
                     "ss_inc_rate": fit.options.ss_inc_rate, **fit.history.to_dict()},
        "provenance": provenance,
        "table7": {"training": training, "validation": validation},
    }
    return doc


def save_damper_fis(path: str | Path, fit: FitResult, name: str, provenance: dict, validation: dict,
                    training: dict) -> None:
    doc = damper_document(fit, name, provenance, validation, training)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(doc, indent=1, default=_json_default) + "\n", encoding="utf-8")


def _json_default(obj: object) -> object:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, tuple):
        return list(obj)
    raise TypeError(f"cannot store {type(obj).__name__} in JSON")


def write_plots(out_dir: Path, name: str, model: AnfisModel, history: TrainingHistory,
                tests: Sequence[DamperTest]) -> list[Path]:
    """FIS surfaces, predicted vs measured force, error curves and step sizes (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [_plot_surfaces(plt, out_dir / f"damper_{name}_surfaces.png", name, model),
             _plot_predictions(plt, out_dir / f"damper_{name}_predicted_vs_measured.png", name, model, tests),
             _plot_history(plt, out_dir / f"damper_{name}_training.png", name, history)]
    return paths


def _plot_surfaces(plt: ModuleType, path: Path, name: str, model: AnfisModel) -> Path:
    (d_lo, d_hi), (v_lo, v_hi), (u_lo, u_hi) = model.input_ranges
    volts = np.linspace(u_lo, u_hi, 3)
    d, v = np.meshgrid(np.linspace(d_lo, d_hi, 41), np.linspace(v_lo, v_hi, 41))
    fig = plt.figure(figsize=(15, 4.5))
    for k, u in enumerate(volts):
        X = np.column_stack([d.ravel(), v.ravel(), np.full(d.size, u)])
        F = model.evaluate(X).reshape(d.shape) / 1000.0
        ax = fig.add_subplot(1, 3, k + 1, projection="3d")
        ax.plot_surface(d, v, F, cmap="viridis", linewidth=0)
        ax.set_xlabel("displacement (mm)")
        ax.set_ylabel("velocity (cm/s)")
        ax.set_zlabel("force (kN)")
        ax.set_title(f"damper {name}, {u:.2f} V")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _plot_predictions(plt: ModuleType, path: Path, name: str, model: AnfisModel, tests: Sequence[DamperTest]) -> Path:
    chosen = [tests[0], tests[-1]] if len(tests) > 1 else list(tests)
    fig, axes = plt.subplots(len(chosen), 3, figsize=(15, 3.6 * len(chosen)), squeeze=False)
    for row, test in zip(axes, chosen, strict=True):
        pred = predict(model, test) / 1000.0
        meas = test.force_N / 1000.0
        row[0].plot(test.t_s, meas, lw=0.8, label="measured")
        row[0].plot(test.t_s, pred, lw=0.8, label="FIS")
        row[0].set_xlabel("time (s)")
        row[0].set_title(test.name)
        row[1].plot(test.disp_mm, meas, lw=0.5)
        row[1].plot(test.disp_mm, pred, lw=0.5)
        row[1].set_xlabel("displacement (mm)")
        row[2].plot(test.vel_cms, meas, lw=0.5)
        row[2].plot(test.vel_cms, pred, lw=0.5)
        row[2].set_xlabel("velocity (cm/s)")
        for ax in row:
            ax.set_ylabel("force (kN)")
            ax.grid(True, alpha=0.3)
        row[0].legend(loc="upper right")
    fig.suptitle(f"damper {name}: FIS prediction vs measured (validation)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _plot_history(plt: ModuleType, path: Path, name: str, history: TrainingHistory) -> Path:
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    epochs = np.arange(1, len(history.train_rmse) + 1)
    ax1.plot(epochs, history.train_rmse, label="training")
    if history.check_rmse:
        ax1.plot(epochs, history.check_rmse, ":", label="checking")
        ax1.plot(history.best_epoch + 1, history.check_rmse[history.best_epoch], "go", label="kept")
    ax1.set_ylabel("RMSE (N)")
    ax1.set_title(f"damper {name}: error curves")
    ax1.legend()
    ax2.plot(epochs, history.step_size, "-x")
    ax2.set_xlabel("epoch")
    ax2.set_ylabel("step size")
    for ax in (ax1, ax2):
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
