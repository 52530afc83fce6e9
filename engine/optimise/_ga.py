"""The improved genetic algorithm of Wang, Yin, Sun & Hu (2007), section 4, as a generic minimiser.

The solver knows nothing about faces: it minimises ``func(X) -> E`` over a box, where ``X`` is the
whole population ``(P, D)`` and ``E`` its ``(P,)`` energies -- one call per generation. It follows
:class:`scipy.optimize.differential_evolution`'s conventions: a solver object, explicit ``rng``,
:class:`scipy.optimize.Bounds`, a ``callback(intermediate_result)`` that stops the run by returning
True, and an :class:`scipy.optimize.OptimizeResult`. Like ``DifferentialEvolutionSolver`` it is
an iterator (``next(solver)`` evaluates one generation; :meth:`~GeneticOptimizer.solve` runs them
all), and :meth:`~GeneticOptimizer.restart` continues one solver through coarse-to-fine stages.

One generation (paper, section 4, steps 2-5)::

    F = C_max - E (0 if E >= C_max)          fitness
    M roulette-wheel draws                   selection, proportional to F
    random pairs, arithmetic blend (Pc)      crossover, children inside the pair's box
    non-uniform mutation (Pm, t/T)           mutation, range shrinks to 0 at t = T
    evaluate the children                    one func call
    best-ever individual replaces the worst  elitism
    R = corr(F_children, F_parents)          adapt Pc (first half) or Pm (second half)
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
from scipy.optimize import Bounds, OptimizeResult

from ._common import (
    STATUS_CALLBACK,
    STATUS_COMPLETED,
    STATUS_TIME_LIMIT,
    Clock,
    as_generator,
    bounds_arrays,
    call_callback,
    check_nonnegative,
    check_positive_int,
    check_probability,
    check_time_limit,
    History,
    make_result,
)
from ._operators import (
    AdaptationRule,
    DiagonalES,
    adapt_probabilities,
    axis_curvature_scale,
    arithmetic_crossover,
    fitness_correlation,
    fitness_from_energy,
    nonuniform_mutation,
    roulette_select,
)

__all__ = ["GeneticOptimizer", "genetic_minimize", "STRATEGIES"]

#: Named strategies. ``"paper"`` is the paper's GA exactly; ``"paper+local"`` adds, after every
#: generation, one extra batched evaluation of ``local_samples`` Gaussian perturbations of the elite
#: (scale: the population's per-gene spread times a success-adapted factor), keeping the best -- a
#: cheap local refinement (an evolution-strategy step on the elite). ``"paper+es"`` appends to every
#: generation's children ``1 + es_samples`` rows of a (μ/μ_w, λ) evolution strategy
#: (:class:`~engine.optimise._operators.DiagonalES`) and evaluates both in the SAME ``func`` call:
#: the GA's operators are untouched, the batched objective sees one large call per generation, and
#: the ES's best sample competes for the elite (and, when better, replaces the worst child).
STRATEGIES = ("paper", "paper+local", "paper+es")

#: How the fitness vectors of successive generations are paired for the correlation ``R``.
ALIGNMENTS = ("parent", "sorted", "index")

#: ``restart()``'s "leave this setting as it is".
_KEEP = object()

_HISTORY_KEYS = ("best", "mean", "generation_best", "pc", "pm", "correlation", "c_max")


class GeneticOptimizer:
    """The paper's improved GA (float encoding, roulette wheel, arithmetic crossover, non-uniform
    mutation, fitness ``C_max - E``, elitism, Pc/Pm adapted from the fitness correlation).

    Parameters
    ----------
    func : callable
        ``func(X, *args) -> E``: ``X`` is ``(P, D)`` float64 (do not modify it), ``E`` is ``(P,)``.
        Called once per generation with the whole population. NaN or infinite energies count as
        ``+inf`` (fitness 0). For elitism to be meaningful ``func`` should be deterministic.
    bounds : scipy.optimize.Bounds or sequence of (low, high)
        Finite box; the initial population is drawn in it and every operator stays in it.
    population_size : int, default 100
        ``M``, individuals per generation. Ignored (taken from the array) when ``init`` is an array.
    generations : int, default 200
        ``T``, generations including the initial one; the objective is called ``T`` times and the
        mutation range reaches 0 at ``t = T``.
    pc, pm : float, default 0.6 and 0.02
        Initial crossover probability (per pair) and mutation probability (per gene, or per
        individual with ``mutation="individual"``); the adaptive rule resets to these values.
    pc_step, pm_step : float, default 0.05 and 0.01
        Increments of the adaptive rule.
    pc_max, pm_max : float, default ``max(0.95, pc)`` and ``max(0.2, pm)``
        Caps of the adaptive rule (must be >= ``pc`` / ``pm``).
    corr_drop_threshold, corr_rise_threshold : float, default 0.05
        First half: raise ``pc`` when ``R`` fell by more than ``corr_drop_threshold`` since the previous
        generation; second half: raise ``pm`` when ``R`` rose by more than ``corr_rise_threshold``.
    adaptive : bool, default True
        False keeps ``pc`` and ``pm`` constant (ablation).
    nonuniformity : float, default 2.0
        ``λ`` of ``Δ(t, z) = z (1 - r^((1 - t/T)^λ))``; the paper gives no value, 2 is Michalewicz's.
    mutation : {"gene", "individual"}, default "gene"
        Each gene mutates with probability ``pm`` / each individual mutates one random gene with
        probability ``pm``.
    c_max : float, "initial" or "generation", default "initial"
        The paper's "relatively large number" ``C_max``. ``"initial"``: fixed after generation 0 at
        ``max E0 + c_max_margin (max E0 - min E0)`` (finite energies): with the default margin 0 the
        largest initial energy, the smallest constant for which ``F >= 0`` over the whole initial
        population; a larger constant only flattens ``F`` and so weakens the selection pressure
        (measured: margin 0.1 is slightly worse). ``"generation"``: the same formula re-evaluated on every generation
        (a sliding scaling window; not the paper). A float: that constant.
    c_max_margin : float, default 0.0
        See ``c_max``.
    correlation_alignment : {"parent", "sorted", "index"}, default "parent"
        How ``F_i`` and ``F_{i-1}`` are paired in ``R``. The paper pairs them by index, but after
        random pairing the index carries no meaning. ``"parent"``: each child's fitness against its
        first parent's (so ``R`` measures how much fitness offspring inherit); ``"sorted"``: both
        vectors sorted (compares the fitness distributions); ``"index"``: literal, by array position.
        Both fitness vectors use the current ``C_max``; ``"parent"`` and ``"sorted"`` look at the
        children before the elite is re-inserted, ``"index"`` at the new population.
    strategy : {"paper", "paper+local"}, default "paper"
        See :data:`STRATEGIES`.
    local_samples : int, default ``max(2, population_size // 10)``
        Perturbations per local step for ``"paper+local"`` (one batched ``func`` call per step).
    local_steps : int, default 1
        Successive local steps per generation for ``"paper+local"`` (each starts from the elite the
        previous one left; sequential steps progress faster than more samples in one step).
    es_samples : int, default ``population_size``
        ``λ``, ES samples per generation for ``"paper+es"`` (plus one row for the ES mean).
    es_sigma : float, default 1.0
        Initial ES step size ``σ`` for ``"paper+es"``, in units of ``es_scale``.
    es_scale : None, "population", "curvature" or (D,) array, default None
        Per-gene ES scale ``s`` for ``"paper+es"``. None: the initial population's standard
        deviation per gene (at least 1e-9 of the bound range), then adapted (``es_adapt_scale``);
        ``"population"``: the current population's standard deviation, every generation;
        ``"curvature"``: ``∝ 1/sqrt(∂²E/∂x_k²)``, measured once at the start by ONE batched call of
        ``2 D`` axis probes ``best ± es_probe_k e_k`` (a diagonal Newton metric; see
        :meth:`_curvature_scale`), then adapted; an array: that scale, then adapted.
    es_probe : (D,) array, optional
        Probe steps for ``es_scale="curvature"`` (default: the initial population's standard
        deviation per gene).
    es_adapt_scale : bool, default True
        ``"paper+es"``: adapt the per-gene scale (diagonal rank-μ update) as well as ``σ``.
    es_step_rule : {"msr", "csa"}, default "msr"
        ``"paper+es"``: σ by the median success rule or by cumulative step-size adaptation.
    init : "random" or (P, D) array, default "random"
        Initial population: uniform in the bounds, or given.
    x0 : (D,) array, optional
        Put into the initial population (replacing individual 0).
    rng : None, int or numpy.random.Generator
        Source of randomness; the run is deterministic given a seed.
    callback : callable, optional
        ``callback(intermediate_result)`` after every generation with an ``OptimizeResult``
        (``x``, ``fun``, ``nit``, ``nfev``, ``history`` so far); returning True stops the run.
    time_limit : float, optional
        Seconds of wall time after which the run stops (checked after each generation).
    args : tuple
        Extra arguments to ``func``.

    Examples
    --------
    One generation at a time, then a second stage on a changed objective with the same solver:

    >>> import numpy as np
    >>> target = np.array([1.0, -1.0])
    >>> sphere = lambda X: np.sum((X - target) ** 2, axis=1)
    >>> solver = GeneticOptimizer(sphere, [(-5, 5), (-5, 5)], population_size=20, generations=30, rng=0)
    >>> x, fun = next(solver)                  # generation 0: the initial population
    >>> first = solver.solve()                 # the other 29
    >>> target = np.array([1.5, -1.0])         # the objective changes between stages
    >>> solver.restart(generations=30)
    >>> second = solver.solve()
    >>> bool(second.fun < 0.1), second.nit, second.nfev == 2 * 30 * 20
    (True, 30, True)
    """

    def __init__(self, func: Callable[..., np.ndarray], bounds: Bounds | Any, *, population_size: int = 100,
                 generations: int = 200, pc: float = 0.6, pm: float = 0.02, pc_step: float = 0.05,
                 pm_step: float = 0.01, pc_max: float | None = None, pm_max: float | None = None,
                 corr_drop_threshold: float = 0.05, corr_rise_threshold: float = 0.05, adaptive: bool = True,
                 nonuniformity: float = 2.0, mutation: str = "gene", c_max: float | str = "initial",
                 c_max_margin: float = 0.0, correlation_alignment: str = "parent", strategy: str = "paper",
                 local_samples: int | None = None, local_steps: int = 1, es_samples: int | None = None,
                 es_sigma: float = 1.0, es_scale: np.ndarray | str | None = None, es_probe: np.ndarray | None = None,
                 es_adapt_scale: bool = True, es_step_rule: str = "msr",
                 init: str | np.ndarray = "random", x0: np.ndarray | None = None,
                 rng: Any = None, callback: Callable[[OptimizeResult], Any] | None = None,
                 time_limit: float | None = None, args: tuple = ()):
        if not callable(func):
            raise TypeError("func must be callable: func(X (P, D)) -> (P,) energies")
        self.func = func
        self.args = tuple(args)
        self.lower, self.upper = bounds_arrays(bounds)
        self.dim = self.lower.shape[0]
        self.generations = check_positive_int("generations", generations)
        if isinstance(init, str):
            if init != "random":
                raise ValueError(f"init: 'random' or a (P, D) array, got {init!r}")
            self.population_size = check_positive_int("population_size", population_size, minimum=2)
            self._init_population = None
        else:
            population = np.array(init, dtype=np.float64)
            if population.ndim != 2 or population.shape[1] != self.dim or population.shape[0] < 2:
                raise ValueError(f"init: expected an array of shape (P >= 2, {self.dim}), got {population.shape}")
            self._check_inside("init", population)
            self.population_size = population.shape[0]
            self._init_population = population
        self.x0 = None
        if x0 is not None:
            x0 = np.array(x0, dtype=np.float64).reshape(-1)
            if x0.shape[0] != self.dim:
                raise ValueError(f"x0: expected {self.dim} values, got {x0.shape[0]}")
            self._check_inside("x0", x0[None])
            self.x0 = x0
        pc, pm = check_probability("pc", pc), check_probability("pm", pm)
        pc_max = max(0.95, pc) if pc_max is None else pc_max
        pm_max = max(0.2, pm) if pm_max is None else pm_max
        self.rule = AdaptationRule(
            pc0=check_probability("pc", pc), pm0=check_probability("pm", pm),
            pc_step=check_nonnegative("pc_step", pc_step), pm_step=check_nonnegative("pm_step", pm_step),
            pc_max=check_probability("pc_max", pc_max), pm_max=check_probability("pm_max", pm_max),
            drop_threshold=check_nonnegative("corr_drop_threshold", corr_drop_threshold),
            rise_threshold=check_nonnegative("corr_rise_threshold", corr_rise_threshold))
        if self.rule.pc_max < self.rule.pc0 or self.rule.pm_max < self.rule.pm0:
            raise ValueError("pc_max/pm_max must be >= pc/pm")
        self.adaptive = bool(adaptive)
        self.nonuniformity = check_nonnegative("nonuniformity", nonuniformity)
        if mutation not in ("gene", "individual"):
            raise ValueError(f"mutation: 'gene' or 'individual', got {mutation!r}")
        self.mutation = mutation
        if isinstance(c_max, str):
            if c_max not in ("initial", "generation"):
                raise ValueError(f"c_max: a number, 'initial' or 'generation', got {c_max!r}")
        else:
            c_max = float(c_max)
            if not np.isfinite(c_max):
                raise ValueError(f"c_max: a finite number, got {c_max!r}")
        self.c_max_mode = c_max
        self.c_max_margin = check_nonnegative("c_max_margin", c_max_margin)
        if correlation_alignment not in ALIGNMENTS:
            raise ValueError(f"correlation_alignment: one of {ALIGNMENTS}, got {correlation_alignment!r}")
        self.correlation_alignment = correlation_alignment
        if strategy not in STRATEGIES:
            raise ValueError(f"strategy: one of {STRATEGIES}, got {strategy!r}")
        self.strategy = strategy
        self.local_samples = (max(2, self.population_size // 10) if local_samples is None
                              else check_positive_int("local_samples", local_samples))
        self.local_steps = check_positive_int("local_steps", local_steps)
        self.es_samples = (self.population_size if es_samples is None
                           else check_positive_int("es_samples", es_samples, minimum=2))
        es_sigma = float(es_sigma)
        if not (np.isfinite(es_sigma) and es_sigma > 0):
            raise ValueError(f"es_sigma: a finite number > 0, got {es_sigma!r}")
        self.es_sigma = es_sigma
        self.es_scale = None
        self.es_scale_mode = "adapt"
        if isinstance(es_scale, str):
            if es_scale not in ("population", "curvature"):
                raise ValueError(f"es_scale: 'population', 'curvature' or a (D,) array, got {es_scale!r}")
            self.es_scale_mode, es_scale = es_scale, None
        if es_scale is not None:
            es_scale = np.array(es_scale, dtype=np.float64).reshape(-1)
            if es_scale.shape[0] != self.dim or not np.all(np.isfinite(es_scale) & (es_scale > 0)):
                raise ValueError(f"es_scale: expected {self.dim} finite values > 0")
            self.es_scale = es_scale
        self.es_adapt_scale = bool(es_adapt_scale)
        if es_step_rule not in ("msr", "csa"):
            raise ValueError(f"es_step_rule: 'msr' or 'csa', got {es_step_rule!r}")
        self.es_step_rule = es_step_rule
        self.es_probe = None
        if es_probe is not None:
            es_probe = np.array(es_probe, dtype=np.float64).reshape(-1)
            if es_probe.shape[0] != self.dim or not np.all(np.isfinite(es_probe) & (es_probe > 0)):
                raise ValueError(f"es_probe: expected {self.dim} finite values > 0")
            self.es_probe = es_probe
        self.rng = as_generator(rng)
        self.callback = callback
        self.time_limit = check_time_limit(time_limit)
        self._es = None
        self.nfev = 0
        self._t = 0                      # generations evaluated in the current stage
        self.population = self.energy = None

    # -- helpers ---------------------------------------------------------------------------------
    def _check_inside(self, name: str, points: np.ndarray) -> None:
        outside = (points < self.lower) | (points > self.upper) | ~np.isfinite(points)
        if outside.any():
            row, col = np.argwhere(outside)[0]
            raise ValueError(f"{name}: value {points[row, col]!r} at [{row}, {col}] is outside the bounds "
                             f"[{self.lower[col]}, {self.upper[col]}]")

    def _evaluate(self, population: np.ndarray) -> np.ndarray:
        energy = np.asarray(self.func(population, *self.args), dtype=np.float64)
        if energy.shape != (population.shape[0],):
            if energy.size == population.shape[0]:
                energy = energy.reshape(population.shape[0])
            else:
                raise ValueError(f"func must return one energy per individual, shape ({population.shape[0]},); "
                                 f"got shape {energy.shape}")
        energy = energy.copy()
        energy[~np.isfinite(energy)] = np.inf
        self.nfev += population.shape[0]
        return energy

    def _c_max_for(self, energy: np.ndarray) -> float:
        finite = energy[np.isfinite(energy)]
        if finite.size == 0:
            raise ValueError("func returned no finite energy for the whole population; cannot derive C_max")
        high, low = finite.max(), finite.min()
        return float(high + self.c_max_margin * (high - low)) if high > low else float(high + max(abs(high), 1.0))

    def _initial_population(self) -> np.ndarray:
        if self._init_population is not None:
            population = self._init_population.copy()
        else:
            population = self.lower + self.rng.random((self.population_size, self.dim)) * (self.upper - self.lower)
        if self.x0 is not None:
            population[0] = self.x0
        return population

    def _result(self, status: int, nit: int, clock: Clock, final: bool = False) -> OptimizeResult:
        # intermediate results (for the callback) get read-only views of the history, the final one copies
        extra = {}
        if self._es is not None:   # so that a coarse-to-fine caller can continue the ES
            extra = dict(es_sigma=float(self._es.sigma), es_scale=self._es.scale.copy())
        return make_result(x=self.best_x.copy(), fun=float(self.best_energy), nit=nit, nfev=self.nfev,
                           status=status, history=self.history.arrays() if final else self.history.view(),
                           seconds=clock.seconds, population=self.population.copy(),
                           population_energies=self.energy.copy(), **extra)

    def _local_refinement(self, population: np.ndarray, energy: np.ndarray) -> None:
        """``paper+local``: one batched evaluation of Gaussian perturbations of the elite.

        The perturbation of gene ``k`` is ``N(0, (s · std_k)^2)``, ``std_k`` the population's spread of
        that gene; the factor ``s`` adapts like an evolution strategy's step: doubled after a success
        (a perturbation beat the elite), multiplied by 0.84 after a failure (so about one success in
        five keeps it constant), within [1e-3, 100]. A better perturbation becomes the elite and
        replaces the worst individual.
        """
        spread = np.maximum(population.std(axis=0), 1e-9 * (self.upper - self.lower))
        trials = self.best_x + self.rng.standard_normal((self.local_samples, self.dim)) * (spread * self._local_scale)
        np.clip(trials, self.lower, self.upper, out=trials)
        trial_energy = self._evaluate(trials)
        best = int(np.argmin(trial_energy))
        if trial_energy[best] < self.best_energy:
            self.best_x, self.best_energy = trials[best].copy(), float(trial_energy[best])
            worst = int(np.argmax(energy))
            population[worst], energy[worst] = self.best_x, self.best_energy
            self._local_scale = min(self._local_scale * 2.0, 100.0)
        else:
            self._local_scale = max(self._local_scale * 0.84, 1e-3)

    def _curvature_scale(self, probe: np.ndarray) -> np.ndarray:
        """Per-gene ES scale ``∝ 1/sqrt(∂²E/∂x_k²)`` at the best point (:func:`axis_curvature_scale`):
        it only re-weights the genes; ``σ`` still sets the step length."""
        return axis_curvature_scale(self._evaluate, self.best_x, self.best_energy, self.lower, self.upper, probe)

    def _es_step(self, es_rows: np.ndarray, es_energy: np.ndarray, children: np.ndarray,
                 child_energy: np.ndarray, c_max: float) -> None:
        """``paper+es``: update the ES; its best row competes for the elite (in place on the children).

        A best ES row that beats the best ever becomes the elite and replaces the worst child (so the
        GA breeds from it). If the GA's children did better than every ES row, the ES mean moves to
        the elite (the two searches share one incumbent; an ES that stalls restarts from the best).
        """
        self._es.tell(es_energy, self.lower, self.upper)
        best_es = int(np.argmin(es_energy))
        if es_energy[best_es] < self.best_energy:
            self.best_x, self.best_energy = es_rows[best_es].copy(), float(es_energy[best_es])
            worst = int(np.argmax(child_energy))
            children[worst], child_energy[worst] = self.best_x, self.best_energy
        elif self.best_energy < es_energy[best_es]:
            self._es.recentre(self.best_x, self.best_energy)

    # -- the run, one generation at a time -------------------------------------------------------
    def __iter__(self) -> "GeneticOptimizer":
        return self

    def __next__(self) -> tuple[np.ndarray, float]:
        """Evaluate the next generation (the initial population first); as scipy's DE solver does.

        Returns
        -------
        x : (D,) ndarray
            The best individual ever seen (of this stage: see :meth:`restart`).
        fun : float
            Its energy.

        Raises
        ------
        StopIteration
            Once the stage's ``generations`` have been evaluated.
        """
        if self._t >= self.generations:
            raise StopIteration
        if self._t == 0:
            self._start()
        else:
            self._breed(self._t - 1)
            if self.strategy == "paper+local":
                for _ in range(self.local_steps):
                    self._local_refinement(self.population, self.energy)
        finite = np.isfinite(self.energy)
        self.history.append(best=self.best_energy,
                            mean=float(np.mean(self.energy[finite])) if finite.any() else np.inf,
                            generation_best=float(self.energy.min()), pc=self._pc, pm=self._pm,
                            correlation=self._correlation, c_max=self._c_max)
        self._t += 1
        return self.best_x.copy(), self.best_energy

    def _start(self) -> None:
        """Generation 0 of a stage: evaluate the initial population, derive ``C_max``, set up the ES."""
        self._local_scale = 1.0
        self.history = History(_HISTORY_KEYS, self.generations)
        population = self._initial_population()
        energy = self._evaluate(population)
        self._c_max = self._c_max_for(energy) if isinstance(self.c_max_mode, str) else self.c_max_mode
        best = int(np.argmin(energy))
        self.best_x, self.best_energy = population[best].copy(), float(energy[best])
        self.population, self.energy = population, energy
        self._es = None
        if self.strategy == "paper+es":
            scale = self.es_scale
            if scale is None:
                scale = population.std(axis=0)
            scale = np.maximum(scale, 1e-9 * (self.upper - self.lower))
            if self.es_scale_mode == "curvature":
                scale = self._curvature_scale(scale if self.es_probe is None else self.es_probe)
            self._es = DiagonalES(self.best_x, scale, self.es_sigma, self.es_samples, self.es_adapt_scale,
                                  self.es_step_rule)
        self._pc, self._pm = self.rule.pc0, self.rule.pm0
        self._correlation_before = self._correlation = np.nan

    def _breed(self, t: int) -> None:
        """Generation ``t + 1`` from generation ``t``: selection, crossover, mutation, one ``func`` call,
        elitism, the correlation ``R`` and the Pc/Pm adaptation (paper, section 4, steps 2-5)."""
        rng, T = self.rng, self.generations
        population, energy = self.population, self.energy
        if self.c_max_mode == "generation" and t > 0:
            self._c_max = self._c_max_for(energy)
        c_max = self._c_max
        fitness = fitness_from_energy(energy, c_max)
        selected = roulette_select(fitness, self.population_size, rng)
        children, order = arithmetic_crossover(population[selected], self._pc, rng)
        children, _ = nonuniform_mutation(children, self.lower, self.upper, t, T, self._pm, self.nonuniformity,
                                          rng, self.mutation)
        if self._es is None:
            child_energy = self._evaluate(children)
        else:   # the ES rows ride along in the same func call as the children
            if self.es_scale_mode == "population":   # the GA's spread as the ES metric
                self._es.scale = np.maximum(population.std(axis=0), 1e-9 * (self.upper - self.lower))
            es_rows = self._es.ask(rng, self.lower, self.upper)
            both = self._evaluate(np.vstack([children, es_rows]))
            child_energy, es_energy = both[:self.population_size], both[self.population_size:]
        child_fitness = fitness_from_energy(child_energy, c_max)
        correlation = self._correlation
        if self.correlation_alignment == "parent":
            correlation = fitness_correlation(child_fitness, fitness[selected[order]])
        elif self.correlation_alignment == "sorted":
            correlation = fitness_correlation(np.sort(child_fitness), np.sort(fitness))
        # elitism: the best ever replaces the worst child
        child_best = int(np.argmin(child_energy))
        if child_energy[child_best] < self.best_energy:
            self.best_x, self.best_energy = children[child_best].copy(), float(child_energy[child_best])
        else:
            worst = int(np.argmax(child_energy))
            children[worst], child_energy[worst] = self.best_x, self.best_energy
            child_fitness[worst] = fitness_from_energy(np.array([self.best_energy]), c_max)[0]
        if self._es is not None:
            self._es_step(es_rows, es_energy, children, child_energy, c_max)
            child_fitness = fitness_from_energy(child_energy, c_max)
        if self.correlation_alignment == "index":
            correlation = fitness_correlation(child_fitness, fitness)
        if self.adaptive:
            self._pc, self._pm = adapt_probabilities(t + 1, T, self._correlation_before, correlation,
                                                     self._pc, self._pm, self.rule)
        self._correlation_before = self._correlation = correlation
        self.population, self.energy = children, child_energy

    def restart(self, generations: int | None = None, *, callback: Any = _KEEP, time_limit: Any = _KEEP) -> None:
        """Begin a new stage from where the run is: the same population, ES step size and ``rng``.

        For coarse-to-fine schedules whose objective changes between stages (a sharper photo, new
        sample points): the next generation re-evaluates the current population, with the best
        individual as row 0, on ``func`` as it is then, and re-derives ``C_max`` and the best from
        those energies (the old ones are not comparable). The mutation schedule ``t/T`` and the
        Pc/Pm adaptation start again; the ES keeps its ``σ`` and, unless ``es_scale`` is
        ``"curvature"`` (re-measured) or ``"population"``, its adapted per-gene scale.

        Parameters
        ----------
        generations : int, optional
            ``T`` of the new stage (default: the previous stage's).
        callback, time_limit : optional
            Replace the callback / the time limit (seconds, measured per :meth:`solve` call).
        """
        if self.population is None:
            raise RuntimeError("restart() needs a run to continue: call solve() or next() first")
        population = self.population.copy()
        population[0] = self.best_x
        self._init_population, self.x0 = population, None
        if self._es is not None:
            self.es_sigma = float(self._es.sigma)
            if self.es_scale_mode == "adapt":
                self.es_scale = self._es.scale.copy()
        if generations is not None:
            self.generations = check_positive_int("generations", generations)
        if callback is not _KEEP:
            self.callback = callback
        if time_limit is not _KEEP:
            self.time_limit = check_time_limit(time_limit)
        self._t = 0

    def solve(self) -> OptimizeResult:
        """Run the (remaining) generations of the stage; returns the best individual ever seen.

        Stops early when the callback returns True or the time limit (from this call on) is reached;
        calling it again then continues the run.

        Returns
        -------
        scipy.optimize.OptimizeResult
            ``x``, ``fun`` (best E ever), ``nit`` (generations evaluated in this stage), ``nfev``
            (individuals evaluated since the solver was made), ``status`` (0 done, 1 stopped by
            callback, 2 time limit), ``message``, ``success``, ``seconds``, ``history`` (per
            generation of this stage: ``best`` E so far, ``mean`` and ``generation_best`` E of that
            generation, the ``pc`` and ``pm`` used to breed the next one, ``correlation`` R with the
            previous generation (NaN for generation 0), ``c_max``), and the final ``population``
            with its ``population_energies``.
        """
        clock = Clock(self.time_limit)
        status = STATUS_COMPLETED
        for _ in self:
            if call_callback(self.callback, lambda: self._result(STATUS_CALLBACK, self._t, clock)):
                status = STATUS_CALLBACK
                break
            if clock.expired():
                status = STATUS_TIME_LIMIT
                break
        return self._result(status, self.history.length, clock, final=True)


def genetic_minimize(func: Callable[..., np.ndarray], bounds: Bounds | Any, **options: Any) -> OptimizeResult:
    """Minimise ``func`` over ``bounds`` with the paper's improved GA.

    A functional front end to :class:`GeneticOptimizer` (``options`` are its keyword arguments).

    Examples
    --------
    >>> import numpy as np
    >>> from scipy.optimize import Bounds
    >>> sphere = lambda X: np.sum((X - 1.0) ** 2, axis=1)
    >>> result = genetic_minimize(sphere, Bounds(-5 * np.ones(3), 5 * np.ones(3)), rng=0, generations=100)
    >>> bool(result.fun < 1e-2)
    True
    """
    return GeneticOptimizer(func, bounds, **options).solve()
