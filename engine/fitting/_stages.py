"""The optimiser step of a fit: coarse-to-fine stages, one runner per method (:data:`STAGE_RUNNERS`).

A fit's optimisation is a list of :class:`Stage` (photo blur, generations or iterations, sample
points). :func:`run_stages` loops over them: before each stage the ``refresh`` hook brings the
objective up to date with the current best (blur, sample points on the visible surface), then the
method's runner continues from the best so far. The GA's runner keeps ONE
:class:`~engine.optimise.GeneticOptimizer` for every stage (``restart`` between them); SGD starts
a new :class:`~engine.optimise.StochasticGradientDescent` per stage from the best point.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.optimize import Bounds, OptimizeResult

from ..objective import MultiPhotoObjective
from ..optimise import STATUS_CALLBACK, GeneticOptimizer, StochasticGradientDescent
from ._options import FitOptions
from ._result import FitProgress

__all__ = ["Stage", "StagesOutcome", "plan_stages", "run_stages", "refresh_stage", "STAGE_RUNNERS", "GARunner",
           "SGDRunner", "INIT_SPREAD"]

#: ``init="estimate"``: the GA's initial population is the estimate plus Gaussian noise of this fraction of
#: each parameter's bound range (a population that starts on the estimate, yet can tell its gradient).
INIT_SPREAD = 0.01


@dataclass(frozen=True)
class Stage:
    """One coarse-to-fine stage of the optimiser.

    Attributes
    ----------
    index : int
        Position in the schedule (0 = coarsest).
    blur : float
        Gaussian σ (px) of the photo the colour term samples.
    units : int
        GA generations or SGD iterations of this stage.
    n_points : int or None
        Sample points of the energy in this stage (None: the objective's ``n_points``).
    """

    index: int
    blur: float
    units: int
    n_points: int | None = None


@dataclass
class StagesOutcome:
    """What the optimiser step hands to the result: the best point and each stage's record."""

    x_free: np.ndarray
    results: list = field(default_factory=list)          # OptimizeResult per stage run
    energy_traces: list = field(default_factory=list)    # best E per generation / E per iteration
    stopped: bool = False                                # the callback stopped the fit

    def history(self) -> dict[str, np.ndarray]:
        """The stages' optimiser histories concatenated, with a ``stage`` index per record."""
        merged: dict[str, list] = {}
        for i, res in enumerate(self.results):
            hst = {k: np.asarray(v) for k, v in dict(res.history).items()}
            for k, v in hst.items():
                merged.setdefault(k, []).append(v)
            n = len(next(iter(hst.values()))) if hst else 0
            merged.setdefault("stage", []).append(np.full(n, i))
        return {k: np.concatenate(v) if len(v) else np.zeros(0) for k, v in merged.items()}

    def energy_history(self) -> np.ndarray:
        return np.concatenate(self.energy_traces) if self.energy_traces else np.zeros(0)


def plan_stages(method: str, opts: FitOptions, total_units: int, ga_settings: dict) -> list[Stage]:
    """The coarse-to-fine schedule: one stage per ``opts.blur``, the units split evenly.

    The GA's coarse stages may use ``ga_settings["coarse_points"]`` sample points (cheaper rows,
    more generations per second); the last stage, whose energy is the result, uses ``n_points``.
    """
    n = len(opts.blur)
    units = [total_units // n + (1 if i < total_units % n else 0) for i in range(n)]
    coarse = ga_settings.get("coarse_points") if method == "ga" else None
    stages = []
    for i, (sigma, u) in enumerate(zip(opts.blur, units)):
        points = None
        if coarse is not None:
            points = opts.n_points if i == n - 1 else min(int(coarse), opts.n_points)
        stages.append(Stage(i, sigma, u, points))
    return stages


def refresh_stage(objective, stage: Stage, x_full: np.ndarray) -> None:
    """Bring the objective up to date for ``stage`` at the current best ``x_full``.

    Sets the stage's blur and redraws the sample points on the surface visible in ``x_full``
    (visibility follows the pose once per stage). Stage 0 keeps the points the objective drew at
    the start pose unless it asks for another number of them.
    """
    objective.set_blur(stage.blur)
    if stage.index > 0 or (stage.n_points is not None and stage.n_points != objective.K):
        objective.resample(x_full, n_points=stage.n_points)


class GARunner:
    """The paper's GA: one solver through every stage (a new stage restarts it on the refreshed
    objective with the population, ES step size and rng it had)."""

    method = "ga"
    progress_every = 1

    def __init__(self, objective: MultiPhotoObjective, opts: FitOptions, ga_settings: dict,
                 rng: np.random.Generator):
        self.objective, self.opts, self.rng = objective, opts, rng
        self.lower, self.upper = objective.layout.free_bounds()
        self.kwargs = {k: v for k, v in ga_settings.items() if k != "coarse_points"}
        if isinstance(self.kwargs.get("es_scale"), str) and self.kwargs["es_scale"] == "curvature" \
                and "es_probe" not in self.kwargs:
            # probe steps of the initial spread at every stage (the population may have collapsed by then)
            self.kwargs["es_probe"] = INIT_SPREAD * (self.upper - self.lower)
        self.solver: GeneticOptimizer | None = None

    def skips(self, stage: Stage) -> bool:
        return stage.units < 2     # generation 0 alone would only re-evaluate the population

    def _initial_population(self, x_free: np.ndarray):
        if self.opts.init == "random":
            return "random"
        spread = INIT_SPREAD * (self.upper - self.lower)
        shape = (self.opts.population, len(self.lower))
        init = np.clip(x_free + self.rng.standard_normal(shape) * spread, self.lower, self.upper)
        init[0] = x_free
        return init

    def run(self, stage: Stage, x_free: np.ndarray, callback, time_limit) -> OptimizeResult:
        if self.solver is None:
            self.solver = GeneticOptimizer(
                self.objective, Bounds(self.lower, self.upper), population_size=self.opts.population,
                generations=stage.units, init=self._initial_population(x_free), rng=self.rng,
                callback=callback, time_limit=time_limit, **self.kwargs)
        else:
            self.solver.restart(stage.units, callback=callback, time_limit=time_limit)
        return self.solver.solve()

    @staticmethod
    def energy_trace(res: OptimizeResult) -> np.ndarray:
        return np.asarray(res.history.get("best", [res.fun]))


class SGDRunner:
    """Blanz & Vetter's SGD: a new run per stage from the best point; per iteration ``sgd_points``
    random sample points in every photo (each photo's colour term estimated as for one photo)."""

    method = "sgd"
    progress_every = 10

    def __init__(self, objective: MultiPhotoObjective, opts: FitOptions, ga_settings: dict,
                 rng: np.random.Generator):
        self.objective, self.opts, self.rng = objective, opts, rng
        self.layout = objective.layout
        self.lower, self.upper = self.layout.free_bounds()
        self.groups = self.layout.sgd_groups()

    def skips(self, stage: Stage) -> bool:
        return False

    def sample_points(self, r: np.random.Generator):
        """The iteration's random subset of every photo's sample points (Blanz & Vetter's minibatch)."""
        return [r.choice(o.K, size=min(self.opts.sgd_points, o.K), replace=False) for o in self.objective.objectives]

    def run(self, stage: Stage, x_free: np.ndarray, callback, time_limit) -> OptimizeResult:
        obj, layout = self.objective, self.layout

        def func_grad(xf, r):
            e, g = obj.energy_and_gradient(layout.to_full(xf), self.sample_points(r))
            obj.nfev += 1
            return e, g[layout.free_index]

        kwargs = dict(full_func=obj, groups=self.groups, iterations=stage.units, rng=self.rng,
                      callback=callback, time_limit=time_limit)
        kwargs.update(self.opts.sgd_settings())
        x0 = np.clip(x_free, self.lower, self.upper)
        return StochasticGradientDescent(func_grad, x0, Bounds(self.lower, self.upper), **kwargs).solve()

    @staticmethod
    def energy_trace(res: OptimizeResult) -> np.ndarray:
        return np.asarray(res.history.get("energy", [res.fun]))


#: One stage runner per method: ``runner(objective, opts, ga_settings, rng)`` with ``skips(stage)``,
#: ``run(stage, x_free, callback, time_limit) -> OptimizeResult`` and ``energy_trace(result)``.
STAGE_RUNNERS = {"ga": GARunner, "sgd": SGDRunner}


def run_stages(method: str, objective: MultiPhotoObjective, stages: list[Stage], opts: FitOptions,
               ga_settings: dict, rng: np.random.Generator, *,
               callback: Callable[[FitProgress], bool | None] | None = None, fit_start: float | None = None,
               refresh: Callable[[MultiPhotoObjective, Stage, np.ndarray], None] = refresh_stage) -> StagesOutcome:
    """Run the optimiser through ``stages``, from ``objective.layout.x_init``.

    Parameters
    ----------
    method : {"ga", "sgd"}
        Key of :data:`STAGE_RUNNERS`.
    objective : MultiPhotoObjective
        The fit's energy over every photo; ``refresh`` updates it before each stage.
    stages : list of Stage
        From :func:`plan_stages`.
    opts : FitOptions
    ga_settings : dict
        The GA's settings (:meth:`FitOptions.ga_settings`).
    rng : numpy.random.Generator
        The optimiser's randomness (also draws the start of ``init="random"``).
    callback : callable, optional
        ``callback(FitProgress)``; True stops the fit.
    fit_start : float, optional
        ``time.perf_counter()`` at the start of the fit (for ``FitProgress.seconds``).
    refresh : callable
        ``refresh(objective, stage, x_full)`` before each stage (default :func:`refresh_stage`).

    Returns
    -------
    StagesOutcome
    """
    t_opt = time.perf_counter()
    fit_start = t_opt if fit_start is None else fit_start
    layout = objective.layout
    lower, upper = layout.free_bounds()
    x_free = layout.to_free(layout.x_init)
    if opts.init == "random":
        x_free = lower + rng.random(len(lower)) * (upper - lower)
    runner = STAGE_RUNNERS[method](objective, opts, ga_settings, rng)
    outcome = StagesOutcome(x_free)
    total = sum(s.units for s in stages)
    done = 0

    def time_share(units: int):
        """This stage's share of the time left, in proportion to its units (so a binding time limit
        still runs every stage, ending on the finest photo)."""
        if opts.time_limit is None:
            return None
        left = max(opts.time_limit - (time.perf_counter() - t_opt), 1e-3)
        return max(left * units / max(total - done, 1), 1e-3)

    def progress_callback(offset: int):
        if callback is None:
            return None

        def report(res: OptimizeResult) -> bool:
            it = offset + int(res.nit)
            if it % runner.progress_every:
                return False
            return bool(callback(FitProgress(method, min(it / total, 1.0), it, float(res.fun), objective.nfev,
                                             time.perf_counter() - fit_start)))
        return report

    for stage in stages:
        if runner.skips(stage):
            continue
        refresh(objective, stage, layout.to_full(outcome.x_free))
        res = runner.run(stage, outcome.x_free, progress_callback(done), time_share(stage.units))
        outcome.results.append(res)
        outcome.energy_traces.append(runner.energy_trace(res))
        outcome.x_free = np.asarray(res.x, np.float64)
        done += stage.units
        if res.status == STATUS_CALLBACK:
            outcome.stopped = True
            break
        # a spent time limit does not skip the later stages: they get their minimal share, so the
        # result is always optimised on the finest photo
    return outcome
