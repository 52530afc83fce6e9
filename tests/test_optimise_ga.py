"""The paper's improved GA (engine.optimise, _ga.py): operators as specified, elitism, adaptation, convergence."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats
from scipy.optimize import Bounds

from engine.optimise import STATUS_CALLBACK, STATUS_TIME_LIMIT, GeneticOptimizer, genetic_minimize
from engine.optimise._operators import (
    AdaptationRule,
    DiagonalES,
    adapt_probabilities,
    diagonal_curvature,
    arithmetic_crossover,
    fitness_correlation,
    fitness_from_energy,
    nonuniform_delta,
    nonuniform_mutation,
    roulette_select,
)

D = 10
SHIFT = np.linspace(-2.0, 2.5, D)          # optimum away from the centre of the box and from 0
BOX = Bounds(np.full(D, -5.12), np.full(D, 5.12))


def shifted_sphere(X):
    return np.sum((X - SHIFT) ** 2, axis=1)


def shifted_rastrigin(X):
    Z = X - SHIFT / 2
    return 10.0 * Z.shape[1] + np.sum(Z ** 2 - 10.0 * np.cos(2 * np.pi * Z), axis=1)


# -- operators --------------------------------------------------------------------------------------

def test_fitness_is_cmax_minus_energy_and_zero_above():
    energy = np.array([1.0, 5.0, 10.0, 12.0, np.inf, np.nan])
    np.testing.assert_array_equal(fitness_from_energy(energy, 10.0), [9.0, 5.0, 0.0, 0.0, 0.0, 0.0])


def test_crossover_children_stay_inside_their_pairs_box():
    rng = np.random.default_rng(0)
    parents = rng.uniform(-3, 7, size=(101, 23))      # odd M: one individual passes through
    children, order = arithmetic_crossover(parents, pc=1.0, rng=rng)
    shuffled = parents[order]
    assert sorted(order.tolist()) == list(range(101))
    for i in range(50):
        x1, x2 = shuffled[2 * i], shuffled[2 * i + 1]
        low, high = np.minimum(x1, x2), np.maximum(x1, x2)
        for child in children[2 * i:2 * i + 2]:
            assert np.all(child >= low) and np.all(child <= high)
        # the two children are mirror blends: their sum is the parents' sum
        np.testing.assert_allclose(children[2 * i] + children[2 * i + 1], x1 + x2, rtol=1e-12, atol=1e-12)
        assert not np.allclose(children[2 * i], x1)   # pc = 1: every pair really crossed
    np.testing.assert_array_equal(children[100], shuffled[100])


def test_crossover_probability_zero_and_rate():
    rng = np.random.default_rng(1)
    parents = rng.uniform(0, 1, size=(400, 5))
    children, order = arithmetic_crossover(parents, pc=0.0, rng=rng)
    np.testing.assert_array_equal(children, parents[order])
    children, order = arithmetic_crossover(parents, pc=0.3, rng=rng)
    crossed = np.any(children[0::2] != parents[order][0::2], axis=1)
    assert 0.2 < crossed.mean() < 0.4                  # 200 pairs, expected 0.3


def test_delta_is_zero_at_the_last_generation_and_in_range():
    rng = np.random.default_rng(2)
    z = rng.uniform(0, 4, 1000)
    r = rng.random(1000)
    np.testing.assert_array_equal(nonuniform_delta(100, 100, z, r, 2.0), 0.0)
    d0 = nonuniform_delta(0, 100, z, r, 2.0)
    np.testing.assert_allclose(d0, z * (1 - r))        # t = 0: uniform over the room
    assert np.all((d0 >= 0) & (d0 <= z))


def test_mutation_stays_in_bounds_and_its_range_shrinks_with_t():
    rng = np.random.default_rng(3)
    lower, upper = np.full(8, -1.0), np.full(8, 3.0)
    population = rng.uniform(-1, 3, size=(2000, 8))
    population[:5] = upper                              # genes sitting on the bounds
    population[5:10] = lower
    T = 50
    mean_step = []
    for t in (0, T // 2, int(0.9 * T)):
        mutated, mask = nonuniform_mutation(population, lower, upper, t, T, 0.5, 2.0, rng)
        assert np.all(mutated >= lower) and np.all(mutated <= upper)
        np.testing.assert_array_equal(mutated[~mask], population[~mask])   # only masked genes move
        assert 0.45 < mask.mean() < 0.55
        mean_step.append(np.abs(mutated - population)[mask].mean())
    assert mean_step[0] > 1.5 * mean_step[1] > 0
    assert mean_step[1] > 1.5 * mean_step[2] > 0
    mutated, mask = nonuniform_mutation(population, lower, upper, T, T, 1.0, 2.0, rng)
    np.testing.assert_array_equal(mutated, population)  # Δ(T, z) = 0


@pytest.mark.parametrize("pm", [0.02, 0.2])   # the sparse (binomial) and the dense sampling path
def test_mutation_rate_per_gene(pm):
    rng = np.random.default_rng(9)
    population = rng.uniform(0, 1, size=(1000, 50))
    mutated, mask = nonuniform_mutation(population, np.zeros(50), np.ones(50), 0, 10, pm, 2.0, rng)
    assert abs(mask.mean() - pm) < 4 * np.sqrt(pm * (1 - pm) / mask.size)
    assert 0.8 * pm < mask[:, :25].mean() < 1.2 * pm and 0.8 * pm < mask[:500].mean() < 1.2 * pm  # spread out
    assert np.all((mutated != population) <= mask)


def test_mutation_moves_both_ways_towards_each_bound():
    rng = np.random.default_rng(4)
    lower, upper = np.zeros(1), np.ones(1)
    population = np.full((4000, 1), 0.5)
    mutated, _ = nonuniform_mutation(population, lower, upper, 0, 10, 1.0, 2.0, rng)
    up, down = (mutated > 0.5).mean(), (mutated < 0.5).mean()
    assert 0.45 < up < 0.55 and 0.45 < down < 0.55     # rnd(2): half up (to b), half down (to a)


def test_mutation_per_individual_mutates_one_gene():
    rng = np.random.default_rng(5)
    population = rng.uniform(0, 1, size=(500, 12))
    _, mask = nonuniform_mutation(population, np.zeros(12), np.ones(12), 0, 10, 0.4, 2.0, rng, mode="individual")
    per_row = mask.sum(axis=1)
    assert set(np.unique(per_row)) <= {0, 1}
    assert 0.33 < per_row.mean() < 0.47


def test_roulette_selects_in_proportion_to_fitness():
    rng = np.random.default_rng(6)
    fitness = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 10.0])
    draws = 60_000
    counts = np.bincount(roulette_select(fitness, draws, rng), minlength=fitness.size)
    assert counts[0] == 0                               # zero fitness: never selected
    expected = draws * fitness[1:] / fitness.sum()
    _, p_value = stats.chisquare(counts[1:], expected)
    assert p_value > 1e-3
    # and a skewed wheel is really not uniform
    assert counts[5] > 8 * counts[1]


def test_roulette_all_zero_fitness_is_uniform():
    rng = np.random.default_rng(7)
    counts = np.bincount(roulette_select(np.zeros(5), 50_000, rng), minlength=5)
    _, p_value = stats.chisquare(counts)
    assert p_value > 1e-3


def test_correlation_matches_pearson_and_degenerate_cases():
    rng = np.random.default_rng(8)
    a, b = rng.random(50), rng.random(50)
    assert fitness_correlation(a, b) == pytest.approx(np.corrcoef(a, b)[0, 1], abs=1e-12)
    assert fitness_correlation(np.ones(5), np.ones(5)) == 1.0
    assert fitness_correlation(np.ones(5), a[:5]) == 0.0


def test_pc_rises_in_the_first_half_and_resets():
    rule = AdaptationRule(pc0=0.6, pm0=0.02, pc_step=0.1, pm_step=0.05, pc_max=0.85, pm_max=0.2,
                          drop_threshold=0.05, rise_threshold=0.05)
    T = 100
    pc, pm = rule.pc0, rule.pm0
    # correlation sequence: falls by 0.1 three times (pc +0.1 each, capped at 0.85), then steady (reset)
    sequence = [0.9, 0.8, 0.7, 0.6, 0.6]
    seen = []
    for t, (before, now) in enumerate(zip(sequence, sequence[1:]), start=1):
        pc, pm = adapt_probabilities(t, T, before, now, pc, pm, rule)
        seen.append(pc)
        assert pm == rule.pm0
    assert seen == pytest.approx([0.7, 0.8, 0.85, 0.6])
    # a drop smaller than the threshold is "not dropped": reset
    pc, _ = adapt_probabilities(10, T, 0.9, 0.87, 0.8, rule.pm0, rule)
    assert pc == rule.pc0
    # a rise in the first half does not touch pm
    _, pm = adapt_probabilities(10, T, 0.2, 0.9, rule.pc0, rule.pm0, rule)
    assert pm == rule.pm0


def test_pm_rises_in_the_second_half_and_resets():
    rule = AdaptationRule(pc0=0.6, pm0=0.02, pc_step=0.1, pm_step=0.05, pc_max=0.9, pm_max=0.1,
                          drop_threshold=0.05, rise_threshold=0.05)
    T = 100
    pc, pm = 0.9, rule.pm0
    sequence = [0.3, 0.4, 0.5, 0.6, 0.6, 0.2]
    seen = []
    for t, (before, now) in enumerate(zip(sequence, sequence[1:]), start=60):
        pc, pm = adapt_probabilities(t, T, before, now, pc, pm, rule)
        seen.append(pm)
        assert pc == rule.pc0                           # second half: pc back at its initial value
    assert seen == pytest.approx([0.07, 0.1, 0.1, 0.02, 0.02])
    # no correlation yet: unchanged
    assert adapt_probabilities(60, T, np.nan, 0.5, 0.7, 0.05, rule) == (0.7, 0.05)


def test_adaptation_runs_inside_the_solver():
    result = genetic_minimize(shifted_rastrigin, BOX, rng=3, generations=120, population_size=60,
                              corr_drop_threshold=0.0, corr_rise_threshold=0.0)
    pc, pm = result.history["pc"], result.history["pm"]
    first, second = slice(2, 59), slice(62, 119)
    assert pc[first].max() > 0.6 and np.all(pm[first] == 0.02)
    assert pm[second].max() > 0.02 and np.all(pc[second] == 0.6)
    assert np.isnan(result.history["correlation"][0]) and np.isfinite(result.history["correlation"][1:]).all()
    fixed = genetic_minimize(shifted_rastrigin, BOX, rng=3, generations=120, population_size=60, adaptive=False)
    assert np.all(fixed.history["pc"] == 0.6) and np.all(fixed.history["pm"] == 0.02)


# -- the solver -----------------------------------------------------------------------------------

def test_elitism_best_is_non_increasing_and_returned():
    seen = []

    def recording_sphere(X):
        energy = shifted_sphere(X)
        seen.append((X.copy(), energy.copy()))
        return energy

    result = genetic_minimize(recording_sphere, BOX, rng=11, generations=60, population_size=40)
    best = result.history["best"]
    assert np.all(np.diff(best) <= 0)
    all_energy = np.concatenate([e for _, e in seen])
    assert result.fun == all_energy.min() == best[-1]
    assert shifted_sphere(result.x[None])[0] == result.fun
    # the elite survives: every generation's best is at least the best of the generations before
    assert np.all(result.history["generation_best"][1:] <= best[:-1])
    np.testing.assert_array_equal(result.history["generation_best"], best)
    assert result.nfev == 60 * 40 and result.nit == 60
    assert all(X.shape == (40, D) for X, _ in seen)     # one call per generation, whole population


def test_minimises_shifted_sphere_10d():
    # measured over seeds 0-5: 0.17-0.63 from a best initial E of 22-46 (random search with the same
    # 30,000 evaluations gets about 10)
    result = genetic_minimize(shifted_sphere, BOX, rng=0, generations=300, population_size=100)
    assert result.fun < 1.0
    assert np.abs(result.x - SHIFT).max() < 0.6
    assert result.history["best"][-1] < 0.05 * result.history["best"][0]


def test_minimises_shifted_sphere_10d_generation_cmax():
    # the per-generation C_max keeps the selection pressure: 4e-4 - 4e-3 over seeds 0-5
    result = genetic_minimize(shifted_sphere, BOX, rng=0, generations=300, population_size=100,
                              c_max="generation")
    assert result.fun < 0.01
    assert np.abs(result.x - SHIFT).max() < 0.05


def test_minimises_rastrigin_10d():
    # measured over seeds 0-5: 7-16 from 93-125 (global minimum 0)
    result = genetic_minimize(shifted_rastrigin, BOX, rng=0, generations=300, population_size=100)
    start = result.history["best"][0]
    assert result.fun < 20.0 and result.fun < 0.2 * start


def test_callback_stops_the_run():
    calls = []

    def callback(intermediate):
        calls.append((intermediate.nit, intermediate.fun, intermediate.nfev, len(intermediate.history["best"])))
        return intermediate.nit >= 7

    result = genetic_minimize(shifted_sphere, BOX, rng=1, generations=100, population_size=20, callback=callback)
    assert result.status == STATUS_CALLBACK and result.message == "stopped by callback"
    assert result.nit == 7 and len(calls) == 7 and result.nfev == 7 * 20
    assert [c[0] for c in calls] == list(range(1, 8)) and calls[-1][3] == 7
    assert calls[-1][1] == result.fun


def test_time_limit_stops_the_run():
    result = genetic_minimize(shifted_sphere, BOX, rng=1, generations=10 ** 6, population_size=20, time_limit=0.2)
    assert result.status == STATUS_TIME_LIMIT and 1 < result.nit < 10 ** 6 and result.seconds < 2


def test_deterministic_with_the_same_seed():
    a = genetic_minimize(shifted_rastrigin, BOX, rng=42, generations=40, population_size=30)
    b = genetic_minimize(shifted_rastrigin, BOX, rng=np.random.default_rng(42), generations=40, population_size=30)
    c = genetic_minimize(shifted_rastrigin, BOX, rng=43, generations=40, population_size=30)
    np.testing.assert_array_equal(a.x, b.x)
    for key in a.history:
        np.testing.assert_array_equal(a.history[key], b.history[key])
    assert not np.array_equal(a.x, c.x)


def test_init_array_and_x0():
    init = np.random.default_rng(0).uniform(-1, 1, size=(16, D))
    x0 = SHIFT.copy()
    result = genetic_minimize(shifted_sphere, BOX, rng=0, generations=3, init=init, x0=x0)
    assert result.fun == 0.0 and np.array_equal(result.x, x0)   # x0 is the optimum and is kept
    assert result.population.shape == (16, D)


def test_paper_plus_local_strategy_improves_the_sphere():
    paper = genetic_minimize(shifted_sphere, BOX, rng=5, generations=150, population_size=50)
    local = genetic_minimize(shifted_sphere, BOX, rng=5, generations=150, population_size=50, strategy="paper+local")
    assert local.fun < paper.fun
    assert local.nfev == 150 * 50 + 149 * 5
    steps = genetic_minimize(shifted_sphere, BOX, rng=5, generations=100, population_size=50, strategy="paper+local",
                             local_steps=10, local_samples=3)
    assert steps.nfev == 100 * 50 + 99 * 10 * 3
    assert steps.fun < local.fun                          # fewer evaluations, sequential steps: better
    assert np.all(np.diff(steps.history["best"]) <= 0)


# -- "paper+es": the batched evolution-strategy step (not the paper) --------------------------------

D_ES = 60
SHIFT_ES = np.linspace(-1.5, 2.0, D_ES)
BOX_ES = Bounds(np.full(D_ES, -5.0), np.full(D_ES, 5.0))
CURVATURE_ES = np.logspace(0, 2, D_ES)          # ellipsoid: curvatures 1 ... 100 (condition 100)


def ellipsoid_es(X):
    return 0.5 * np.sum(CURVATURE_ES * (X - SHIFT_ES) ** 2, axis=1)


def near_start(population, seed):
    # the fit's situation: an estimate off the optimum, the population a small spread around it
    rng = np.random.default_rng(seed)
    estimate = SHIFT_ES + 0.5 * rng.standard_normal(D_ES)
    return np.clip(estimate + 0.1 * rng.standard_normal((population, D_ES)), -5, 5)


def test_diagonal_curvature_is_exact_on_a_quadratic_with_unequal_steps():
    h = np.array([2.0, 0.5, 1.0, 3.0])
    x, hp, hm = np.array([0.3, -1.0, 2.0, 0.0]), np.array([0.1, 0.2, 0.3, 0.4]), np.array([0.2, 0.2, 0.05, 0.0])
    f = lambda X: 0.5 * np.sum(h * X ** 2, axis=-1) + X @ np.array([1.0, -2.0, 0.5, 0.0])  # noqa: E731
    curv = diagonal_curvature(f(x + np.diag(hp)), f(x - np.diag(hm)), f(x), hp, hm)
    np.testing.assert_allclose(curv[:3], h[:3], rtol=1e-9)
    assert np.isnan(curv[3])                       # one-sided (clipped at a bound): unknown


def test_es_batches_into_one_call_per_generation_and_beats_paper_and_local_at_equal_evaluations():
    calls = []

    def counted(X):
        calls.append(X.shape[0])
        return ellipsoid_es(X)

    P, T = 20, 60
    es = genetic_minimize(counted, BOX_ES, rng=3, generations=T, init=near_start(P, 0), strategy="paper+es",
                          es_samples=20, c_max="generation", es_scale="curvature")
    # one func call per generation (the ES rows ride along with the children: P + 1 + λ rows), plus
    # the one curvature probe (2 D rows) after the initial population
    assert len(calls) == T + 1 and calls[:2] == [P, 2 * D_ES] and set(calls[2:]) == {P + 1 + 20}
    assert es.nfev == sum(calls)
    assert np.all(np.diff(es.history["best"]) <= 0)
    budget = es.nfev
    paper = genetic_minimize(ellipsoid_es, BOX_ES, rng=3, generations=budget // P, init=near_start(P, 0),
                             c_max="generation")
    local = genetic_minimize(ellipsoid_es, BOX_ES, rng=3, generations=budget // (P + 30), init=near_start(P, 0),
                             c_max="generation", strategy="paper+local", local_steps=10, local_samples=3)
    assert paper.nfev <= budget and local.nfev <= budget
    start = ellipsoid_es(near_start(P, 0)).min()
    # at equal evaluations (and with 11x fewer func calls than paper+local) it ends lower
    assert es.fun < 0.7 * local.fun and es.fun < 0.1 * paper.fun and es.fun < 0.01 * start


def test_es_curvature_scale_follows_one_over_sqrt_curvature():
    calls = []

    def counted(X):
        calls.append(X.shape[0])
        return ellipsoid_es(X)

    res = genetic_minimize(counted, BOX_ES, rng=0, generations=2, init=near_start(10, 1), strategy="paper+es",
                           es_scale="curvature", es_probe=np.full(D_ES, 0.1), es_adapt_scale=False)
    assert calls[1] == 2 * D_ES                     # the probe: ONE call of 2 D axis steps
    ratio = res.es_scale / (1.0 / np.sqrt(CURVATURE_ES))
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-6)   # exact for a quadratic, up to normalisation
    # and it pays on the ill-conditioned ellipsoid at the same budget
    plain = genetic_minimize(ellipsoid_es, BOX_ES, rng=4, generations=60, init=near_start(20, 2),
                             strategy="paper+es", es_samples=20)
    curved = genetic_minimize(ellipsoid_es, BOX_ES, rng=4, generations=60, init=near_start(20, 2),
                              strategy="paper+es", es_samples=20, es_scale="curvature")
    assert curved.fun < 0.5 * plain.fun


@pytest.mark.parametrize("rule", ["msr", "csa"])
def test_es_step_size_grows_when_too_small_and_shrinks_when_too_large(rule):
    rng = np.random.default_rng(0)
    sphere = lambda X: np.sum(X ** 2, axis=1)  # noqa: E731
    lower, upper = np.full(D_ES, -1e6), np.full(D_ES, 1e6)
    small = DiagonalES(np.full(D_ES, 3.0), np.ones(D_ES), 1e-4, 20, adapt_scale=False, step_rule=rule)
    large = DiagonalES(np.full(D_ES, 3.0), np.ones(D_ES), 1e3, 20, adapt_scale=False, step_rule=rule)
    for _ in range(40):
        for es in (small, large):
            es.tell(sphere(es.ask(rng, lower, upper)), lower, upper)
    assert small.sigma > 3e-4 and large.sigma < 3e2


def test_es_run_is_deterministic_and_continues_from_its_state():
    kw = dict(rng=7, generations=30, init=near_start(12, 3), strategy="paper+es", es_scale="curvature")
    a, b = genetic_minimize(ellipsoid_es, BOX_ES, **kw), genetic_minimize(ellipsoid_es, BOX_ES, **kw)
    assert a.fun == b.fun and np.array_equal(a.x, b.x) and a.es_sigma == b.es_sigma
    more = genetic_minimize(ellipsoid_es, BOX_ES, rng=8, generations=30, init=a.population, strategy="paper+es",
                            es_sigma=a.es_sigma, es_scale=a.es_scale)
    assert more.fun <= a.fun


def test_operators_never_leave_the_bounds_in_a_run():
    lower, upper = np.arange(D) - 1.0, np.arange(D) + 0.5

    def check(X):
        assert np.all(X >= lower) and np.all(X <= upper)
        return shifted_sphere(X)

    genetic_minimize(check, Bounds(lower, upper), rng=2, generations=50, population_size=31, pm=0.3)


@pytest.mark.parametrize("kwargs, match", [
    (dict(bounds=Bounds(np.full(3, -np.inf), np.ones(3))), "finite"),
    (dict(bounds=[(0, 1), (2, 1)]), "lower > upper"),
    (dict(pc=1.5), "probability"),
    (dict(population_size=1), "population_size"),
    (dict(generations=0), "generations"),
    (dict(c_max="huge"), "c_max"),
    (dict(strategy="best1bin"), "strategy"),
    (dict(strategy="paper+es", es_step_rule="1/5"), "es_step_rule"),
    (dict(strategy="paper+es", es_scale="hessian"), "es_scale"),
    (dict(strategy="paper+es", es_sigma=0.0), "es_sigma"),
    (dict(strategy="paper+es", es_scale=np.array([1.0, -1.0, 1.0])), "es_scale"),
    (dict(x0=np.full(3, 9.0)), "outside the bounds"),
    (dict(init=np.zeros((4, 2))), r"shape \(P >= 2, 3\)"),
])
def test_bad_options_are_clear_errors(kwargs, match):
    options = dict(bounds=Bounds(np.zeros(3), np.ones(3)))
    options.update(kwargs)
    bounds = options.pop("bounds")
    with pytest.raises(ValueError, match=match):
        GeneticOptimizer(shifted_sphere, bounds, **options)


def test_func_returning_the_wrong_shape_is_a_clear_error():
    with pytest.raises(ValueError, match="one energy per individual"):
        genetic_minimize(lambda X: np.zeros(3), BOX, rng=0, generations=2, population_size=8)


def test_nan_energies_count_as_worst():
    def sometimes_nan(X):
        energy = shifted_sphere(X)
        energy[::3] = np.nan
        return energy

    result = genetic_minimize(sometimes_nan, BOX, rng=0, generations=30, population_size=30)
    assert np.isfinite(result.fun) and np.isfinite(result.history["best"]).all()


# -- one generation at a time; one solver through several stages -----------------------------------

def test_next_evaluates_one_generation_and_stops_after_the_last():
    solver = GeneticOptimizer(shifted_sphere, BOX, population_size=12, generations=5, rng=3)
    x, fun = next(solver)
    assert solver.nfev == 12 and fun == solver.best_energy and np.array_equal(x, solver.best_x)
    steps = [fun for _, fun in solver]
    assert len(steps) == 4 and solver.nfev == 5 * 12
    assert all(b <= a for a, b in zip([fun] + steps, steps))          # elitist: the best never gets worse
    with pytest.raises(StopIteration):
        next(solver)
    # iterating by hand is the same run as solve()
    whole = genetic_minimize(shifted_sphere, BOX, population_size=12, generations=5, rng=3)
    assert whole.fun == steps[-1]
    np.testing.assert_array_equal(whole.x, solver.best_x)


@pytest.mark.parametrize("strategy, es_scale", [("paper", None), ("paper+local", None), ("paper+es", "curvature"),
                                                ("paper+es", None), ("paper+es", "population")])
def test_restart_continues_like_a_fresh_solver_from_the_carried_state(strategy, es_scale):
    """What the fit did by hand between coarse-to-fine stages, one solver does with restart()."""
    target = {"now": SHIFT_ES}
    func = lambda X: 0.5 * np.sum(CURVATURE_ES * (X - target["now"]) ** 2, axis=1)   # noqa: E731
    kw = dict(strategy=strategy, c_max="generation")
    if strategy == "paper+es":
        kw.update(es_scale=es_scale, es_samples=16)
    init = near_start(12, 1)

    one = GeneticOptimizer(func, BOX_ES, generations=15, init=init, rng=np.random.default_rng(4), **kw)
    a1 = one.solve()
    target["now"] = SHIFT_ES + 0.2                  # the objective changes between the stages
    one.restart(10)
    a2 = one.solve()

    target["now"] = SHIFT_ES
    rng = np.random.default_rng(4)
    b1 = GeneticOptimizer(func, BOX_ES, generations=15, init=init, rng=rng, **kw).solve()
    target["now"] = SHIFT_ES + 0.2
    population = b1.population.copy()
    population[0] = b1.x
    carried = dict(kw)
    if strategy == "paper+es":
        carried["es_sigma"] = b1.es_sigma
        if es_scale is None:
            carried["es_scale"] = b1.es_scale
    b2 = GeneticOptimizer(func, BOX_ES, generations=10, init=population, rng=rng, **carried).solve()

    assert a1.fun == b1.fun
    assert a2.fun == b2.fun and np.array_equal(a2.x, b2.x) and a2.nit == 10
    for key in b2.history:
        np.testing.assert_array_equal(a2.history[key], b2.history[key])
    assert a2.nfev == b1.nfev + b2.nfev                 # one solver counts every evaluation


def test_restart_needs_a_run_and_solve_continues_after_a_callback_stop():
    solver = GeneticOptimizer(shifted_sphere, BOX, population_size=10, generations=20, rng=0,
                              callback=lambda r: r.nit == 5)
    with pytest.raises(RuntimeError, match="restart"):
        solver.restart(5)
    first = solver.solve()
    assert first.status == STATUS_CALLBACK and first.nit == 5
    solver.callback = None
    rest = solver.solve()
    assert rest.nit == 20 and rest.fun <= first.fun and rest.nfev == 20 * 10
