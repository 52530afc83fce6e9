"""Stochastic gradient descent as Blanz & Vetter (1999) fit their morphable model -- the paper's baseline.

Generic: ``func_grad(x, rng) -> (E, grad)`` evaluates the energy and its gradient on a fresh random
subset (of triangles, for a face) drawn from ``rng``; the solver only sees numbers. Each iteration
(Wang et al. 2007, section 4, steps 2-5)::

    E, g = func_grad(x, rng)                  random subset, analytic gradient
    x   <- clip(x - λ[group] * m² * g, bounds)  per-group step sizes λ, per-dimension metric m

The step sizes are *found by trial* (the paper's "采用尝试的方法确定迭代步长"): at the start and every
``retune_every`` iterations, for every group a ladder of step sizes is tried from the current point along
the current gradient and the one that lowers E most is kept (on ``full_func`` when given -- all trials in
one batched call -- else on the stochastic estimate with common random numbers). The run cannot diverge:
a non-finite E or gradient, or a monitored E that stays above ``divergence_factor`` times the best seen,
sends x back to the best point seen with all step sizes halved.

With ``metric="curvature"`` the descent runs in the coordinates ``x / m``, ``m ∝ 1/sqrt(∂²E/∂x_k²)``
measured once at the start: a diagonal Newton preconditioner, so that a group's one step size suits
both its stiff and its soft dimensions (Blanz & Vetter 2003's stochastic Newton takes the full Hessian).
"""

from __future__ import annotations

from collections import deque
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
    check_positive_int,
    check_time_limit,
    History,
    make_result,
)
from ._operators import axis_curvature_scale

__all__ = ["StochasticGradientDescent", "sgd_minimize", "STATUS_DIVERGED"]

#: ``status`` when the run kept diverging after ``max_backtracks`` backtracks (``success`` is False).
STATUS_DIVERGED = 3

#: Default trial ladder: multiples of the current step size tried for every group.
DEFAULT_LADDER = tuple(4.0 ** np.arange(-3, 4))


class StochasticGradientDescent:
    """Blanz & Vetter's stochastic gradient descent with trial step sizes and divergence guard.

    Parameters
    ----------
    func_grad : callable
        ``func_grad(x (D,), rng, *args) -> (E: float, grad: (D,))``, stochastic: draw the random subset
        from ``rng``.
    x0 : (D,) array
        Start; must lie inside ``bounds``.
    bounds : scipy.optimize.Bounds or sequence of (low, high)
        Every iterate is clipped to it (infinite bounds are allowed).
    full_func : callable, optional
        ``full_func(X (P, D)) -> (P,)``, the deterministic (full) energy, batched. Used for the step
        size trials (one batched call per trial) and for divergence/best-point monitoring every
        ``check_every`` iterations. Without it both use the stochastic estimate.
    groups : (D,) int array, optional
        Group label per dimension (e.g. shape / colour / pose / light); one step size per group.
        Default: one step size per parameter (as Blanz & Vetter's λ_i).
    iterations : int, default 1000
        The fixed iteration cap (func_grad calls in the main loop).
    step_sizes : float or (n_groups,) array, optional
        Initial step sizes (the trial ladder is centred on them). Default: per group, the step that
        moves by ``initial_step_fraction`` of the group's mean box width along the initial gradient.
    initial_step_fraction : float, default 0.01
        See ``step_sizes``; for infinite bounds the width is taken as ``2 (|x0| + 1)``. Also the
        curvature probe of ``metric="curvature"``, as a fraction of each dimension's width.
    metric : None, "curvature" or (D,) array, default None
        A per-dimension scale ``m`` (> 0): each step is ``λ[group] m² ∇E``, i.e. descent in the
        coordinates ``x / m``. ``"curvature"`` (needs ``full_func``): ``m ∝ 1/sqrt(∂²E/∂x_k²)`` at
        ``x0``, from ONE batched call of ``2 D`` axis probes (:func:`axis_curvature_scale`, the GA's
        ES metric), so that one step size per group suits its stiff and soft dimensions alike (in a
        morphable model's σ units the leading components are far stiffer than the last). None:
        plain gradient steps (Blanz & Vetter 1999).
    step_ladder : sequence of float, default ``4**(-3..3)``
        Multipliers of the current step size tried per group.
    retune_every : int, default 100
        Iterations between step-size trials (0: only at the start).
    check_every : int, default 10
        With ``full_func``: iterations between full evaluations (monitoring and best-point tracking).
    smoothing_window : int, default 10
        Without ``full_func``: the monitored energy is the mean of each (non-overlapping) window of
        ``smoothing_window`` stochastic energies.
    divergence_factor : float, default 2.0
        A monitored energy above ``divergence_factor × best`` for ``divergence_patience`` consecutive
        checks is divergence (and so, at once, is a non-finite E or gradient). On divergence x goes
        back to the best point seen and every step size is halved (quartered on a second divergence
        before a new best point, and so on).
    divergence_patience : int, default 3
    max_backtracks : int, default 30
        After this many backtracks the run gives up (status 3, ``success`` False) and returns the best.
    trial_rounds : int, default 4
        Rounds of a step-size trial: a group whose best step is the ladder's largest is tried again with
        the ladder centred on it; one none of whose steps lowers E with the ladder shifted down by its
        span.
    step_safety : float, default 0.5
        The trial's best steps are multiplied by this factor before use (the greedy best step of each
        group is at the edge of stability once all groups move together on fresh random subsets).
    verify_iterations : int, default 3
        After a trial the combined step must lower E on this many successive iterations (on one fixed
        random subset), else all steps are halved; 0 disables the check.
    blowup_factor : float, default 100
        A single stochastic energy above ``blowup_factor`` times the median of the last 20 accepted
        stochastic energies is divergence at once (without waiting for the next check).
    trial_batch : int, default 512
        Rows per ``full_func`` call in the trials (bounds the objective's memory).
    rng, callback, time_limit, args
        As for :class:`engine.optimise.GeneticOptimizer`; the callback runs after every iteration.
    """

    def __init__(self, func_grad: Callable[..., tuple[float, np.ndarray]], x0: np.ndarray, bounds: Bounds | Any, *,
                 full_func: Callable[[np.ndarray], np.ndarray] | None = None, groups: np.ndarray | None = None,
                 iterations: int = 1000, step_sizes: float | np.ndarray | None = None,
                 initial_step_fraction: float = 0.01, metric: str | np.ndarray | None = None,
                 step_ladder: tuple[float, ...] = DEFAULT_LADDER,
                 retune_every: int = 100, check_every: int = 10, smoothing_window: int = 10,
                 divergence_factor: float = 2.0, divergence_patience: int = 3, max_backtracks: int = 30,
                 trial_rounds: int = 4, step_safety: float = 0.5, verify_iterations: int = 3, blowup_factor: float = 100.0,
                 trial_batch: int = 512, rng: Any = None, callback: Callable[[OptimizeResult], Any] | None = None,
                 time_limit: float | None = None, args: tuple = ()):
        if not callable(func_grad):
            raise TypeError("func_grad must be callable: func_grad(x, rng) -> (E, grad)")
        if full_func is not None and not callable(full_func):
            raise TypeError("full_func must be callable: full_func(X (P, D)) -> (P,) or None")
        self.func_grad, self.full_func, self.args = func_grad, full_func, tuple(args)
        self.x0 = np.array(x0, dtype=np.float64).reshape(-1)
        self.dim = self.x0.shape[0]
        self.lower, self.upper = bounds_arrays(bounds, self.dim, require_finite=False)
        if not np.isfinite(self.x0).all():
            raise ValueError("x0: every value must be finite")
        outside = (self.x0 < self.lower) | (self.x0 > self.upper)
        if outside.any():
            k = int(np.flatnonzero(outside)[0])
            raise ValueError(f"x0[{k}] = {self.x0[k]!r} is outside the bounds [{self.lower[k]}, {self.upper[k]}]")
        if groups is None:
            self.group_of = np.arange(self.dim)
        else:
            labels = np.asarray(groups).reshape(-1)
            if labels.shape[0] != self.dim:
                raise ValueError(f"groups: one label per dimension ({self.dim}) needed, got {labels.shape[0]}")
            _, self.group_of = np.unique(labels, return_inverse=True)
        self.n_groups = int(self.group_of.max()) + 1
        self.iterations = check_positive_int("iterations", iterations)
        self.initial_step_fraction = float(initial_step_fraction)
        if not self.initial_step_fraction > 0:
            raise ValueError(f"initial_step_fraction: > 0 needed, got {initial_step_fraction!r}")
        self.metric_mode, self.metric = None, None
        if isinstance(metric, str):
            if metric != "curvature":
                raise ValueError(f"metric: None, 'curvature' or a (D,) array, got {metric!r}")
            if full_func is None:
                raise ValueError("metric='curvature' needs full_func (the probes are one batched call)")
            self.metric_mode = "curvature"
        elif metric is not None:
            m = np.array(metric, dtype=np.float64).reshape(-1)
            if m.shape[0] != self.dim or not np.all(np.isfinite(m) & (m > 0)):
                raise ValueError(f"metric: expected {self.dim} finite values > 0")
            self.metric_mode, self.metric = "given", m
        self._metric2 = np.ones(self.dim)
        self.initial_steps = None
        if step_sizes is not None:
            steps = np.broadcast_to(np.asarray(step_sizes, dtype=np.float64), (self.n_groups,)).copy()
            if not (np.isfinite(steps).all() and (steps > 0).all()):
                raise ValueError("step_sizes: positive finite values needed, one per group (or one for all)")
            self.initial_steps = steps
        ladder = np.asarray(step_ladder, dtype=np.float64).reshape(-1)
        if ladder.size == 0 or not (ladder > 0).all():
            raise ValueError("step_ladder: a non-empty sequence of positive multipliers needed")
        self.ladder = ladder
        self.retune_every = check_positive_int("retune_every", retune_every, minimum=0)
        self.check_every = check_positive_int("check_every", check_every)
        self.smoothing_window = check_positive_int("smoothing_window", smoothing_window)
        self.divergence_factor = float(divergence_factor)
        if not self.divergence_factor > 1:
            raise ValueError(f"divergence_factor: > 1 needed, got {divergence_factor!r}")
        self.divergence_patience = check_positive_int("divergence_patience", divergence_patience)
        self.max_backtracks = check_positive_int("max_backtracks", max_backtracks, minimum=0)
        self.trial_batch = check_positive_int("trial_batch", trial_batch)
        self.trial_rounds = check_positive_int("trial_rounds", trial_rounds)
        self.step_safety = float(step_safety)
        if not 0 < self.step_safety <= 1:
            raise ValueError(f"step_safety: a factor in (0, 1] needed, got {step_safety!r}")
        self.verify_iterations = check_positive_int("verify_iterations", verify_iterations, minimum=0)
        self.blowup_factor = float(blowup_factor)
        if not self.blowup_factor > 1:
            raise ValueError(f"blowup_factor: > 1 needed, got {blowup_factor!r}")
        self.rng = as_generator(rng)
        self.callback = callback
        self.time_limit = check_time_limit(time_limit)

    # -- evaluations ----------------------------------------------------------------------------
    def _func_grad(self, x: np.ndarray, rng: np.random.Generator) -> tuple[float, np.ndarray]:
        energy, gradient = self.func_grad(x, rng, *self.args)
        gradient = np.asarray(gradient, dtype=np.float64).reshape(-1)
        if gradient.shape[0] != self.dim:
            raise ValueError(f"func_grad must return a gradient of {self.dim} values, got {gradient.shape[0]}")
        self.njev += 1
        self.nfev += 1
        return float(energy), gradient

    def _full(self, points: np.ndarray) -> np.ndarray:
        out = np.empty(points.shape[0])
        for start in range(0, points.shape[0], self.trial_batch):
            chunk = points[start:start + self.trial_batch]
            values = np.asarray(self.full_func(chunk), dtype=np.float64).reshape(-1)
            if values.shape[0] != chunk.shape[0]:
                raise ValueError(f"full_func must return one energy per row ({chunk.shape[0]}), got {values.shape[0]}")
            out[start:start + chunk.shape[0]] = values
        self.nfev += points.shape[0]
        out[~np.isfinite(out)] = np.inf
        return out

    def _energies(self, points: np.ndarray, seed: int) -> np.ndarray:
        """Energies of trial points: full_func if given, else the stochastic estimate on one common subset."""
        if self.full_func is not None:
            return self._full(points)
        out = np.empty(points.shape[0])
        for i, point in enumerate(points):
            value = self._func_grad(point, np.random.default_rng(seed))[0]
            out[i] = value if np.isfinite(value) else np.inf
        return out

    # -- step sizes ----------------------------------------------------------------------------
    def _widths(self, x: np.ndarray) -> np.ndarray:
        width = self.upper - self.lower
        return np.where(np.isfinite(width), width, 2.0 * (np.abs(x) + 1.0))

    def _measure_metric(self, x: np.ndarray) -> np.ndarray:
        """``m`` at ``x``: given, or from the energy's axis curvature (one batched call)."""
        if self.metric_mode == "given":
            return self.metric
        probe = self.initial_step_fraction * self._widths(x)
        energy = float(self._full(x[None])[0])
        return axis_curvature_scale(self._full, x, energy, self.lower, self.upper, probe)

    def _default_steps(self, x: np.ndarray, gradient: np.ndarray) -> np.ndarray:
        width = self._widths(x)
        gradient = self._metric2 * gradient       # the step's direction, in x's units
        mean_width = np.bincount(self.group_of, width, self.n_groups) / np.bincount(self.group_of, None, self.n_groups)
        rms = np.sqrt(np.bincount(self.group_of, gradient ** 2, self.n_groups) /
                      np.bincount(self.group_of, None, self.n_groups))
        steps = self.initial_step_fraction * mean_width / np.maximum(rms, 1e-300)
        return np.where(rms > 0, steps, self.initial_step_fraction * mean_width)

    def _step(self, x: np.ndarray, gradient: np.ndarray, steps: np.ndarray) -> np.ndarray:
        return np.clip(x - steps[self.group_of] * self._metric2 * gradient, self.lower, self.upper)

    def _trial_points(self, x: np.ndarray, gradient: np.ndarray, groups: np.ndarray,
                      candidates: np.ndarray) -> np.ndarray:
        """Rows ``i * L + l``: ``x`` with group ``groups[i]`` stepped by ``candidates[i, l]`` along ``-g``."""
        n_ladder = candidates.shape[1]
        slot = np.full(self.n_groups, -1)
        slot[groups] = np.arange(groups.size)
        dims = np.flatnonzero(slot[self.group_of] >= 0)
        points = np.repeat(x[None], groups.size * n_ladder, axis=0)
        rows = slot[self.group_of[dims]][:, None] * n_ladder + np.arange(n_ladder)[None, :]
        direction = self._metric2 * gradient
        points[rows, dims[:, None]] -= candidates[slot[self.group_of[dims]]] * direction[dims, None]
        return np.clip(points, self.lower, self.upper, out=points)

    def _trial(self, x: np.ndarray, gradient: np.ndarray, steps: np.ndarray) -> np.ndarray:
        """Find the step sizes by trial from ``x`` along ``-gradient`` (one batched evaluation per round).

        1. Every group tries its step times every ladder multiplier; the multiple that lowers E most is
           kept. A group whose best is the ladder's top is tried again with the ladder re-centred on that
           top, one where nothing lowers E with the ladder shifted down by its span, for at most ``trial_rounds`` rounds; a group
           that never improves gets the smallest step tried (safe; the next trial can raise it).
        2. Where the best is inside the ladder, the parabola through it and its two neighbours gives a
           refined step (exact for a quadratic along the line), kept if it is better still.
        3. The combined step (all groups at once -- they interact) must lower E over
           ``verify_iterations`` successive iterations on one fixed random subset; otherwise all steps
           are halved and it is verified again (at most 20 times). This catches steps that lower E once
           but are unstable.
        """
        seed = int(self.rng.integers(2 ** 63))
        if self.full_func is None:
            # the trial energies come from one fixed random subset: descend along *its* gradient, so
            # that small enough steps always lower them
            _, gradient = self._func_grad(x, np.random.default_rng(seed))
        span = self.ladder.max() / self.ladder.min()
        n_ladder = self.ladder.size
        chosen = steps.copy()
        chosen_energy = np.full(self.n_groups, np.inf)
        neighbours = np.full((self.n_groups, 3, 2), np.nan)     # (step, E) below, at, above the best
        pending = np.arange(self.n_groups)
        candidates = steps[:, None] * self.ladder[None, :]      # indexed by group
        base = None
        for round_ in range(self.trial_rounds):
            points = self._trial_points(x, gradient, pending, candidates[pending])
            if base is None:
                energies = self._energies(np.vstack([x[None], points]), seed)
                base, energies = energies[0], energies[1:]
            else:
                energies = self._energies(points, seed)
            energies = energies.reshape(pending.size, n_ladder)
            tried = candidates[pending]
            best = np.argmin(energies, axis=1)
            best_energy = energies[np.arange(pending.size), best]
            improves = best_energy < base
            better = improves & (best_energy <= chosen_energy[pending])
            chosen[pending[better]] = tried[better, best[better]]
            chosen_energy[pending[better]] = best_energy[better]
            # Not improved yet (far too large, or noise-dominated): the smallest step tried so far.
            never = ~improves & ~np.isfinite(chosen_energy[pending])
            chosen[pending[never]] = tried[never].min(axis=1)
            inside = better & (best > 0) & (best < n_ladder - 1)
            for offset in (-1, 0, 1):
                column = np.clip(best + offset, 0, n_ladder - 1)
                neighbours[pending[inside], offset + 1, 0] = tried[inside, column[inside]]
                neighbours[pending[inside], offset + 1, 1] = energies[inside, column[inside]]
            go_up, go_down = improves & (best == n_ladder - 1), ~improves
            if not (go_up.any() or go_down.any()) or round_ == self.trial_rounds - 1:
                break
            candidates = candidates.copy()
            candidates[pending[go_up]] *= self.ladder.max() / np.median(self.ladder)   # re-centred on the top
            candidates[pending[go_down]] /= span
            pending = pending[go_up | go_down]
        # -- parabolic refinement ----------------------------------------------------------------------
        fit = np.flatnonzero(np.isfinite(neighbours[:, :, 1]).all(axis=1))
        if fit.size:
            (s0, s1, s2), (e0, e1, e2) = neighbours[fit, :, 0].T, neighbours[fit, :, 1].T
            numerator = (s1 - s0) ** 2 * (e1 - e2) - (s1 - s2) ** 2 * (e1 - e0)
            denominator = (s1 - s0) * (e1 - e2) - (s1 - s2) * (e1 - e0)
            with np.errstate(divide="ignore", invalid="ignore"):
                vertex = s1 - 0.5 * numerator / denominator
            ok = np.isfinite(vertex) & (vertex > s0) & (vertex < s2)
            if ok.any():
                groups = fit[ok]
                energies = self._energies(self._trial_points(x, gradient, groups, vertex[ok][:, None]), seed)
                better = energies < chosen_energy[groups]
                chosen[groups[better]] = vertex[ok][better]
        # -- stability of the combined step ----------------------------------------------------------
        # The greedy best step of one group, taken together with the others' and on other random
        # subsets, is at the edge of stability; a safety factor keeps the descent calm.
        chosen = chosen * self.step_safety
        for _ in range(20):
            if self._stable(x, chosen, seed):
                break
            chosen = chosen * 0.5
        return chosen

    def _stable(self, x: np.ndarray, steps: np.ndarray, seed: int) -> bool:
        """Does the combined step lower E on ``verify_iterations`` successive iterations (fixed subset)?"""
        energy, gradient = self._func_grad(x, np.random.default_rng(seed))
        for _ in range(self.verify_iterations):
            x = self._step(x, gradient, steps)
            new_energy, gradient = self._func_grad(x, np.random.default_rng(seed))
            if not (np.isfinite(new_energy) and np.isfinite(gradient).all() and new_energy < energy):
                return False
            energy = new_energy
        return True

    # -- the run -----------------------------------------------------------------------------------
    def solve(self) -> OptimizeResult:
        """Run the descent; returns the best point seen (by the monitored energy).

        Returns
        -------
        scipy.optimize.OptimizeResult
            ``x``, ``fun`` (full E at ``x`` with ``full_func``, else the smoothed stochastic E), ``nit``,
            ``nfev`` (func_grad calls + full_func rows), ``njev`` (func_grad calls), ``status``
            (0 done, 1 callback, 2 time limit, 3 gave up diverging), ``message``, ``success``, ``seconds``,
            ``step_sizes`` (final, per group), ``metric`` (the per-dimension ``m``, or None), ``groups``
            (group index per dimension), ``backtracks``, ``history``: per iteration ``energy``
            (stochastic E), ``monitored`` (the energy divergence is judged on; NaN where not evaluated),
            ``step_scale`` (geometric mean of the step sizes over their initial values), ``backtracked``
            (1 where the run backtracked).
        """
        clock = Clock(self.time_limit)
        rng = self.rng
        self.nfev = self.njev = 0
        history = History(("energy", "monitored", "step_scale", "backtracked"), self.iterations)
        x = self.x0.copy()
        if self.metric_mode is not None:
            self.metric = self._measure_metric(x)
            self._metric2 = self.metric ** 2
        steps = None
        reference_steps = None
        best_x, best_monitored = x.copy(), np.inf
        recent = deque(maxlen=self.smoothing_window)
        typical = deque(maxlen=20)      # recent stochastic energies that passed the blow-up test
        strikes = consecutive = 0
        backtracks = 0
        status = STATUS_COMPLETED
        message = None
        for k in range(self.iterations):
            energy, gradient = self._func_grad(x, rng)
            finite = np.isfinite(energy) and np.isfinite(gradient).all()
            if finite and steps is None:
                steps = self.initial_steps if self.initial_steps is not None else self._default_steps(x, gradient)
                steps = self._trial(x, gradient, steps)
                reference_steps = steps.copy()
            elif finite and self.retune_every and k % self.retune_every == 0:
                steps = self._trial(x, gradient, steps)
            # -- monitoring -------------------------------------------------------------------------
            monitored = np.nan
            if finite:
                if self.full_func is not None:
                    if k % self.check_every == 0:
                        monitored = float(self._full(x[None])[0])
                else:
                    # the mean of non-overlapping windows of stochastic energies (noise averages out)
                    recent.append(energy)
                    if len(recent) == recent.maxlen:
                        monitored = float(np.mean(recent))
                        recent.clear()
            # Non-finite E or gradient, an infinite full E, or one stochastic E far above the recent
            # typical stochastic E (compared like with like: func_grad's E may be scaled differently
            # from full_func's) is divergence at once.
            blowup = finite and len(typical) > 0 and energy > self.blowup_factor * abs(np.median(typical))
            diverged = not finite or monitored == np.inf or blowup
            if finite and not blowup:
                typical.append(energy)
            if np.isfinite(monitored) and not diverged:
                if monitored < best_monitored:
                    best_x, best_monitored = x.copy(), monitored
                    strikes = consecutive = 0
                elif monitored > best_monitored + (self.divergence_factor - 1.0) * abs(best_monitored):
                    strikes += 1
                    diverged = strikes >= self.divergence_patience
                else:
                    strikes = 0
            history.append(energy=energy, monitored=monitored,
                           step_scale=_geometric_mean_ratio(steps, reference_steps) if steps is not None else 1.0,
                           backtracked=1.0 if diverged else 0.0)
            if diverged:
                backtracks += 1
                if backtracks > self.max_backtracks:
                    status, message = STATUS_DIVERGED, f"still diverging after {self.max_backtracks} backtracks"
                    break
                # back to the best point, step sizes halved (quartered if it diverges again before
                # finding a better point, and so on)
                consecutive += 1
                x = best_x.copy()
                if steps is not None:
                    steps = steps * 0.5 ** consecutive
                recent.clear()
                strikes = 0
            else:
                x = self._step(x, gradient, steps)
            if call_callback(self.callback, lambda: self._result(best_x, best_monitored, x, k + 1, history,
                                                                 steps, backtracks, STATUS_CALLBACK, clock)):
                status = STATUS_CALLBACK
                break
            if clock.expired():
                status = STATUS_TIME_LIMIT
                break
        # -- the final point counts too -----------------------------------------------------------------
        if self.full_func is not None and status != STATUS_DIVERGED:
            final = float(self._full(x[None])[0])
            if final < best_monitored:
                best_x, best_monitored = x.copy(), final
        elif not np.isfinite(best_monitored) and recent:
            best_x, best_monitored = x.copy(), float(np.mean(recent))
        return self._result(best_x, best_monitored, x, history.length, history, steps, backtracks,
                            status, clock, message, final=True)

    def _result(self, best_x, best_monitored, x, nit, history, steps, backtracks, status, clock,
                message=None, final=False) -> OptimizeResult:
        fields = dict(x=best_x.copy(), fun=float(best_monitored), nit=nit, nfev=self.nfev, njev=self.njev,
                      status=status, history=history.arrays() if final else history.view(), seconds=clock.seconds,
                      step_sizes=None if steps is None else steps.copy(), groups=self.group_of.copy(),
                      backtracks=backtracks, last_x=x.copy(),
                      metric=None if self.metric_mode is None else self.metric.copy())
        if status == STATUS_DIVERGED:
            fields.update(success=False, message=message)
        return make_result(**fields)


def sgd_minimize(func_grad: Callable[..., tuple[float, np.ndarray]], x0: np.ndarray, bounds: Bounds | Any,
                 **options: Any) -> OptimizeResult:
    """Minimise with Blanz & Vetter's stochastic gradient descent.

    A functional front end to :class:`StochasticGradientDescent` (``options`` are its keyword arguments:
    ``full_func``, ``groups``, ``iterations``, ``step_sizes``, ``rng``, ``callback``, ``time_limit``, ...).
    """
    return StochasticGradientDescent(func_grad, x0, bounds, **options).solve()


def _geometric_mean_ratio(steps: np.ndarray, reference: np.ndarray) -> float:
    """The step sizes' geometric mean relative to their reference (history); a group stepped to 0 (a
    bound it presses against) counts as 0, not as log 0."""
    ratio = np.asarray(steps, np.float64) / np.asarray(reference, np.float64)
    if np.any(ratio <= 0):
        return 0.0
    return float(np.exp(np.mean(np.log(ratio))))
