"""ANFIS: gradients, recovery of a known Sugeno FIS, step-size rules, export, and the exact seat."""

from __future__ import annotations

import numpy as np
import pytest

from fis.anfis import (
    Seat,
    _should_decrease,
    _should_increase,
    grid_init,
    premise_gradient,
    solve_consequents,
    train,
)
from fis.compiled import CompiledFIS


def _known_fis(seat: Seat | None = None):
    """A 2-input, 2x3-rule first-order Sugeno FIS with premises moved off the grid start."""
    rng = np.random.default_rng(7)
    X = rng.uniform(-1.0, 1.0, (2000, 2))
    truth = grid_init(X, [2, 3], input_ranges=[(-1.0, 1.0), (-1.0, 1.0)], seat=seat)
    truth.c[0] = truth.c[0] + np.array([0.3, -0.2])
    truth.a[1] = truth.a[1] * np.array([1.3, 0.8, 1.1])
    truth.b[0] = np.array([1.5, 2.5])
    truth.theta = rng.normal(size=truth.theta.shape)
    return X, truth


@pytest.mark.parametrize("seat", [None, Seat((0.1, 0.2))])
def test_premise_gradient_matches_finite_differences(seat: Seat | None) -> None:
    X, truth = _known_fis()
    y = truth.evaluate(X)
    model = grid_init(X, [2, 3], input_ranges=[(-1.0, 1.0), (-1.0, 1.0)], seat=seat)
    model.theta = np.random.default_rng(3).normal(size=model.theta.shape)
    grads = dict(zip("abc", premise_gradient(model, X, y), strict=True))

    def loss(m) -> float:
        return 0.5 * float(np.sum((m.evaluate(X) - y) ** 2))

    h = 1e-6
    for name in "abc":
        for i, j in ((0, 1), (1, 2)):
            plus, minus = model.copy(), model.copy()
            getattr(plus, name)[i][j] += h
            getattr(minus, name)[i][j] -= h
            numeric = (loss(plus) - loss(minus)) / (2 * h)
            assert grads[name][i][j] == pytest.approx(numeric, rel=1e-5, abs=1e-6), (name, i, j)


def test_anfis_recovers_a_known_sugeno_fis_from_its_data() -> None:
    X, truth = _known_fis()
    y = truth.evaluate(X)
    X_check = np.random.default_rng(11).uniform(-1.0, 1.0, (500, 2))
    start = grid_init(X, [2, 3], input_ranges=[(-1.0, 1.0), (-1.0, 1.0)])
    best, hist = train(start, X, y, epochs=250, step_size=0.01, X_check=X_check, y_check=truth.evaluate(X_check))
    spread = float(np.std(y))
    # Least squares alone (epoch 1, premises still at the grid start) leaves a visible error ...
    assert hist.train_rmse[0] > 0.02 * spread
    # ... which the premise learning removes: the trained FIS reproduces the truth on unseen inputs.
    assert hist.check_rmse[hist.best_epoch] < 0.2 * hist.check_rmse[0]
    err = np.abs(best.evaluate(X_check) - truth.evaluate(X_check))
    assert float(np.sqrt(np.mean(err**2))) < 0.01 * spread
    assert hist.best_epoch == int(np.argmin(hist.check_rmse))


def test_least_squares_is_exact_when_the_premises_are_right() -> None:
    X, truth = _known_fis()
    model = truth.copy()
    model.theta[:] = 0.0
    solve_consequents(model, X, truth.evaluate(X))
    np.testing.assert_allclose(model.theta, truth.theta, rtol=1e-6, atol=1e-6)


def test_step_size_rules_follow_matlab() -> None:
    assert _should_increase([5.0, 4.0, 3.0, 2.0, 1.0], last_change=0)
    assert not _should_increase([5.0, 4.0, 3.5, 3.6, 1.0], last_change=0)
    assert not _should_increase([5.0, 4.0, 3.0, 2.0, 1.0], last_change=2)  # needs 4 new decreases
    assert _should_decrease([1.0, 2.0, 1.0, 2.0, 1.5], last_change=0)  # up down up down
    assert not _should_decrease([5.0, 4.0, 3.0, 2.0, 1.0], last_change=0)


def test_step_size_grows_while_the_error_keeps_falling() -> None:
    X, truth = _known_fis()
    start = grid_init(X, [2, 3], input_ranges=[(-1.0, 1.0), (-1.0, 1.0)])
    _, hist = train(start, X, truth.evaluate(X), epochs=12, step_size=1e-4)
    assert hist.step_size[0] == 1e-4
    assert max(hist.step_size) == pytest.approx(1e-4 * 1.1**2)  # grew at epochs 5 and 9


def test_exported_fis_evaluated_by_the_engine_equals_the_forward_pass() -> None:
    X, truth = _known_fis(seat=Seat((0.1, 0.2)))
    fis = truth.to_fis("known")
    assert (fis.type, fis.and_method, fis.defuzz_method, fis.sugeno_order) == ("sugeno", "prod", "wtaver", 1)
    assert {mf.type for v in fis.inputs for mf in v.mfs} == {"gbellmf"}
    engine = CompiledFIS(fis).evaluate_batch(X)[:, 0]
    np.testing.assert_allclose(engine, truth.evaluate_core(X), rtol=1e-12, atol=1e-12)
    seated = (1.0 - truth.seat.firing(X)) * engine
    np.testing.assert_allclose(seated, truth.evaluate(X), rtol=1e-12, atol=1e-12)


def test_seat_gives_exactly_zero_at_zero_motion_for_every_voltage() -> None:
    rng = np.random.default_rng(5)
    X = np.column_stack([rng.uniform(-25, 25, 3000), rng.uniform(-30, 30, 3000), rng.uniform(0, 1.2, 3000)])
    y = 400.0 * X[:, 1] + 300.0 * X[:, 0] + 5000.0 * X[:, 2] + 2000.0  # an offset: f(0, 0, V) != 0
    seated = grid_init(X, [2, 2, 2], seat=Seat((0.5, 0.6, 0.0)))
    plain = grid_init(X, [2, 2, 2])
    train(seated, X, y, epochs=3, step_size=0.1)
    train(plain, X, y, epochs=3, step_size=0.1)
    origin = np.column_stack([np.zeros(7), np.zeros(7), np.linspace(0.0, 1.2, 7)])
    assert np.all(seated.evaluate(origin) == 0.0)
    assert np.all(np.abs(plain.evaluate(origin)) > 100.0)  # without the seat the FIS pushes at rest
    assert np.all(Seat((0.0, 0.0, 0.0)).firing(origin) == 0.0)  # a seat on no input is no seat
    # a few seat widths away the seat is out of the way
    away = np.array([[5.0, 6.0, 0.6]])
    assert seated.evaluate(away)[0] == pytest.approx(seated.evaluate_core(away)[0], rel=1e-3)
