"""Blanz & Vetter's stochastic gradient descent (engine.optimise, _sgd.py): convergence, bounds, no divergence."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import Bounds

from engine.optimise import STATUS_CALLBACK, STATUS_TIME_LIMIT, StochasticGradientDescent, sgd_minimize

D = 12
ROWS = 300
BATCH = 40


class NoisyLeastSquares:
    """``E(x) = Σ_rows (a·x - b)²`` with noisy, inconsistent rows: a random subset per call is noisy
    even at the optimum. ``func_grad`` scales the subset to the full sum (unbiased)."""

    def __init__(self, seed=0, dim=D, conditioning=1.5):
        rs = np.random.default_rng(seed)
        self.A = rs.standard_normal((ROWS, dim)) * np.logspace(0, conditioning, dim)
        self.x_true = rs.uniform(-1, 1, dim)
        self.b = self.A @ self.x_true + 0.3 * rs.standard_normal(ROWS)
        self.x_star = np.linalg.lstsq(self.A, self.b, rcond=None)[0]
        self.calls = []

    def func_grad(self, x, rng):
        self.calls.append(x.copy())
        rows = rng.choice(ROWS, BATCH, replace=False)
        residual = self.A[rows] @ x - self.b[rows]
        scale = ROWS / BATCH
        return scale * float(residual @ residual), 2.0 * scale * self.A[rows].T @ residual

    def full(self, X):
        residual = X @ self.A.T - self.b
        return np.einsum("pr,pr->p", residual, residual)


BOX = Bounds(np.full(D, -3.0), np.full(D, 3.0))


@pytest.mark.parametrize("with_full", [True, False])
def test_minimises_a_noisy_quadratic(with_full):
    problem = NoisyLeastSquares(0)
    x0 = np.zeros(D)
    result = sgd_minimize(problem.func_grad, x0, BOX, full_func=problem.full if with_full else None,
                          iterations=600, rng=0, groups=np.arange(D) // 4)
    e_star, e0 = problem.full(problem.x_star[None])[0], problem.full(x0[None])[0]
    e_end = problem.full(result.x[None])[0]
    # from E(0) ~ 1e5 to within a few % of the least-squares minimum (~27)
    assert e_end - e_star < 1e-3 * (e0 - e_star)
    assert np.abs(result.x - problem.x_star).max() < 0.05
    assert result.nit == 600 and result.njev >= 600 and result.nfev >= result.njev
    # with the full energy to judge steps by, no backtrack is needed; on the stochastic estimate
    # alone the guard may step in once or twice (measured: 0-1 over seeds 0-5)
    assert result.backtracks <= (0 if with_full else 2) and result.success
    assert set(result.history) >= {"energy", "monitored", "step_scale", "backtracked"}
    assert result.history["energy"].shape == (600,)
    if with_full:
        assert result.fun == pytest.approx(e_end)


def test_respects_the_bounds():
    problem = NoisyLeastSquares(1)
    lower, upper = problem.x_star - 0.5, problem.x_star + 0.5
    lower[:4] = problem.x_star[:4] + 0.2                # optimum outside the box in 4 dimensions
    upper[:4] = problem.x_star[:4] + 1.0
    x0 = (lower + upper) / 2
    result = sgd_minimize(problem.func_grad, x0, Bounds(lower, upper), full_func=problem.full, iterations=300, rng=1)
    visited = np.array(problem.calls)
    assert np.all(visited >= lower) and np.all(visited <= upper)
    assert np.all(result.x >= lower) and np.all(result.x <= upper)
    # the constrained optimum presses against the lower bound of the first dimension(s)
    assert np.isclose(result.x[:4], lower[:4], atol=0.05).any()


@pytest.mark.parametrize("with_full", [True, False])
def test_recovers_from_a_far_too_large_step(with_full):
    problem = NoisyLeastSquares(2)
    x0 = np.zeros(D)
    result = sgd_minimize(problem.func_grad, x0, Bounds(np.full(D, -np.inf), np.full(D, np.inf)),
                          full_func=problem.full if with_full else None, iterations=400, rng=2,
                          step_sizes=1e3, retune_every=0)
    energy = result.history["energy"]
    assert np.isfinite(result.fun) and np.isfinite(result.x).all()
    e_end, e0 = problem.full(result.x[None])[0], problem.full(x0[None])[0]
    assert e_end < 1e-2 * e0                             # it converged, not just survived
    # and never ran away: no energy after the first 50 iterations above the start
    assert np.all(energy[50:] < problem.full(x0[None])[0])


def test_backtracks_when_the_step_size_blows_up():
    problem = NoisyLeastSquares(3)
    # the trial is disabled (a one-rung ladder, no safety factor, no stability check) at a step 100x
    # too large: only the divergence guard can save the run
    result = sgd_minimize(problem.func_grad, np.zeros(D), BOX, full_func=problem.full, iterations=300, rng=3,
                          step_sizes=0.05, step_ladder=(1.0,), retune_every=0, check_every=1,
                          step_safety=1.0, verify_iterations=0)
    assert result.backtracks >= 1 and result.history["backtracked"].sum() == result.backtracks
    assert result.step_sizes.max() < 0.05                # halved on every backtrack
    assert problem.full(result.x[None])[0] < 0.01 * problem.full(np.zeros((1, D)))[0]


def test_blow_up_is_caught_between_full_checks():
    problem = NoisyLeastSquares(3)
    # full checks only every 1000 iterations: the single-energy blow-up test must catch the divergence
    unbounded = Bounds(np.full(D, -np.inf), np.full(D, np.inf))
    result = sgd_minimize(problem.func_grad, np.zeros(D), unbounded, full_func=problem.full, iterations=300, rng=3,
                          step_sizes=0.05, step_ladder=(1.0,), retune_every=0, check_every=1000,
                          step_safety=1.0, verify_iterations=0)
    energy = result.history["energy"]
    assert result.backtracks >= 1
    blown = energy > 100 * energy[0]
    assert blown.any() and np.all(result.history["backtracked"][blown] == 1)   # caught at once, every time
    assert np.all(energy[-100:] < energy[0])
    assert problem.full(result.x[None])[0] < 0.01 * problem.full(np.zeros((1, D)))[0]


def test_differently_scaled_stochastic_energy_raises_no_false_alarm():
    problem = NoisyLeastSquares(7)

    def scaled(x, rng):                                  # e.g. a sum where full_func is a mean
        energy, gradient = problem.func_grad(x, rng)
        return 1e4 * energy, 1e4 * gradient

    result = sgd_minimize(scaled, np.zeros(D), BOX, full_func=problem.full, iterations=300, rng=7,
                          groups=np.arange(D) // 4)
    assert result.backtracks == 0
    assert problem.full(result.x[None])[0] < 1e-3 * problem.full(np.zeros((1, D)))[0]


def test_nan_energy_is_divergence_and_is_recovered():
    problem = NoisyLeastSquares(4)

    def fragile(x, rng):
        energy, gradient = problem.func_grad(x, rng)
        if np.abs(x).max() > 2.0:                          # outside a trust region the model "breaks"
            return np.nan, np.full_like(gradient, np.nan)
        return energy, gradient

    result = sgd_minimize(fragile, np.zeros(D), Bounds(np.full(D, -10.0), np.full(D, 10.0)), iterations=200,
                          rng=4, step_sizes=0.5, retune_every=0, step_ladder=(1.0,), step_safety=1.0,
                          verify_iterations=0)
    assert result.backtracks >= 1 and np.isfinite(result.fun) and np.abs(result.x).max() <= 2.0


def test_trial_picks_the_line_search_step_per_group():
    # separable quadratic, curvature c per group: the best step along the gradient is 1 / (2 c)
    curvature = np.repeat([1.0, 100.0, 1e4], 3)
    centre = np.linspace(-0.5, 0.5, 9)

    def full(X):
        return np.sum(curvature * (X - centre) ** 2, axis=1)

    def func_grad(x, rng):
        return float(full(x[None])[0]), 2 * curvature * (x - centre)

    solver = StochasticGradientDescent(func_grad, np.full(9, 0.9), Bounds(np.full(9, -100.0), np.full(9, 100.0)),
                                       full_func=full, groups=np.repeat([0, 1, 2], 3), iterations=20, rng=0,
                                       step_sizes=1e-4, step_safety=1.0, retune_every=0)  # 5000x too small for group 0
    result = solver.solve()
    ratio = result.step_sizes / (1 / (2 * np.array([1.0, 100.0, 1e4])))
    # the ladder (factor 4) brackets the optimum, the parabola through the bracket hits it
    np.testing.assert_allclose(ratio, 1.0, rtol=1e-6)
    assert full(result.x[None])[0] < 1e-12 * full(np.full((1, 9), 0.9))[0]
    # with the default safety factor the steps are half the line-search optimum
    halved = StochasticGradientDescent(func_grad, np.full(9, 0.9), Bounds(np.full(9, -100.0), np.full(9, 100.0)),
                                       full_func=full, groups=np.repeat([0, 1, 2], 3), iterations=1, rng=0,
                                       step_sizes=1e-4).solve()
    np.testing.assert_allclose(halved.step_sizes / result.step_sizes, 0.5, rtol=1e-6)


def test_callback_and_time_limit():
    problem = NoisyLeastSquares(5)
    seen = []

    def stop_at_25(intermediate):
        seen.append(intermediate.nit)
        return intermediate.nit == 25

    result = sgd_minimize(problem.func_grad, np.zeros(D), BOX, iterations=1000, rng=5, callback=stop_at_25)
    assert result.status == STATUS_CALLBACK and result.nit == 25 and seen == list(range(1, 26))
    result = sgd_minimize(problem.func_grad, np.zeros(D), BOX, iterations=10 ** 7, rng=5, time_limit=0.2)
    assert result.status == STATUS_TIME_LIMIT and result.seconds < 2


def test_deterministic_with_the_same_seed():
    a = sgd_minimize(NoisyLeastSquares(6).func_grad, np.zeros(D), BOX, iterations=100, rng=9)
    b = sgd_minimize(NoisyLeastSquares(6).func_grad, np.zeros(D), BOX, iterations=100, rng=9)
    c = sgd_minimize(NoisyLeastSquares(6).func_grad, np.zeros(D), BOX, iterations=100, rng=10)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.history["energy"], b.history["energy"])
    assert not np.array_equal(a.x, c.x)


@pytest.mark.parametrize("kwargs, match", [
    (dict(x0=np.full(D, 5.0)), "outside the bounds"),
    (dict(groups=np.zeros(3)), "one label per dimension"),
    (dict(step_sizes=-1.0), "step_sizes"),
    (dict(iterations=0), "iterations"),
    (dict(divergence_factor=0.5), "divergence_factor"),
    (dict(metric="newton"), "metric"),
    (dict(metric="curvature"), "needs full_func"),
    (dict(metric=np.ones(3)), "metric"),
    (dict(metric=-np.ones(D)), "metric"),
])
def test_bad_options_are_clear_errors(kwargs, match):
    problem = NoisyLeastSquares(0)
    options = dict(x0=np.zeros(D))
    options.update(kwargs)
    x0 = options.pop("x0")
    with pytest.raises(ValueError, match=match):
        StochasticGradientDescent(problem.func_grad, x0, BOX, **options)


class StiffAndSoft:
    """``E(x) = Σ_k c_k (x_k - x*_k)²`` plus row noise, with curvatures ``c_k`` over four decades in
    ONE step-size group: the case of a morphable model's σ-unit coefficients (the leading components
    far stiffer than the last)."""

    def __init__(self, seed=0):
        rs = np.random.default_rng(seed)
        self.c = np.logspace(0, 4, D)
        self.x_star = rs.uniform(-1, 1, D)

    def func_grad(self, x, rng):
        noise = 0.01 * rng.standard_normal(D) * np.sqrt(self.c)
        return float(self.c @ (x - self.x_star) ** 2), 2.0 * self.c * (x - self.x_star) + noise

    def full(self, X):
        return ((X - self.x_star) ** 2) @ self.c


def test_curvature_metric_preconditions_one_group():
    problem = StiffAndSoft(0)
    x0 = np.zeros(D)
    runs = {m: StochasticGradientDescent(problem.func_grad, x0, BOX, full_func=problem.full, groups=np.zeros(D),
                                         iterations=200, rng=1, metric=m).solve() for m in (None, "curvature")}
    plain, newton = runs[None], runs["curvature"]
    assert plain.metric is None
    # on a quadratic the probes' second differences are exact: m ∝ 1/sqrt(c)
    ratio = newton.metric * np.sqrt(problem.c)
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-6)
    # one step size limited by the stiffest axis leaves the soft ones where they started; the metric
    # moves every axis at its own rate
    soft = slice(0, 3)
    assert np.abs(plain.x[soft] - problem.x_star[soft]).max() > 0.1
    assert np.abs(newton.x - problem.x_star).max() < 0.01
    assert problem.full(newton.x[None])[0] < 1e-2 * problem.full(plain.x[None])[0]
    # the probes are one batched call of 2 D rows (+ the centre), counted in nfev
    assert newton.nfev >= plain.nfev


def test_given_metric_is_used_as_is():
    problem = StiffAndSoft(0)
    m = 1.0 / np.sqrt(problem.c)
    res = StochasticGradientDescent(problem.func_grad, np.zeros(D), BOX, full_func=problem.full, groups=np.zeros(D),
                                    iterations=100, rng=1, metric=m).solve()
    np.testing.assert_array_equal(res.metric, m)
    assert np.abs(res.x - problem.x_star).max() < 0.01
