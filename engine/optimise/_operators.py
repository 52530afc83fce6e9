"""The genetic operators of the paper's improved GA (Wang et al. 2007, section 4), vectorised.

Each operator works on a whole population, ``(M, D)`` float64, with no per-individual Python loop.
They are public within the package so that the tests can drive them directly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np


def fitness_from_energy(energy: np.ndarray, c_max: float) -> np.ndarray:
    """The paper's fitness ``F = C_max - E`` if ``E < C_max`` else 0 (non-finite ``E`` → 0)."""
    energy = np.asarray(energy, dtype=np.float64)
    fitness = c_max - energy
    fitness[~(fitness > 0)] = 0.0  # also catches NaN and -inf (E = +inf or NaN)
    return fitness


def roulette_select(fitness: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """Roulette-wheel selection: ``count`` indices drawn with probability proportional to ``fitness``.

    Vectorised as a cumulative sum and a binary search. An individual with zero fitness can never be
    drawn; if every fitness is zero the draw is uniform (the wheel has no area).
    """
    fitness = np.asarray(fitness, dtype=np.float64)
    n = fitness.shape[0]
    cumulative = np.cumsum(fitness)
    total = cumulative[-1]
    if not (total > 0 and np.isfinite(total)):
        return rng.integers(0, n, size=count)
    spins = rng.random(count) * total
    # side="right": a spin in [cum[j-1], cum[j]) lands on j, so zero-width slots are never hit.
    return np.minimum(np.searchsorted(cumulative, spins, side="right"), n - 1)


def arithmetic_crossover(parents: np.ndarray, pc: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The paper's crossover (section 4.1) on ``M`` selected individuals.

    The ``M`` individuals are shuffled into ``floor(M/2)`` pairs; each pair crosses with probability
    ``pc``: with one uniform ``a_i`` per gene, ``y1 = a x1 + (1 - a) x2`` and ``y2 = a x2 + (1 - a) x1``.
    Children therefore lie in their pair's bounding box (clipped to it, against rounding). An odd
    individual out and pairs that do not cross pass through unchanged.

    Returns
    -------
    children : (M, D) ndarray
    order : (M,) ndarray of int
        ``children[j]`` descends from ``parents[order[j]]`` (its first parent: the one with weight ``a``).
    """
    m = parents.shape[0]
    order = rng.permutation(m)
    children = parents[order]  # fancy indexing: a copy
    n_pairs = m // 2
    if n_pairs == 0:
        return children, order
    crosses = np.flatnonzero(rng.random(n_pairs) < pc)
    if crosses.size == 0:
        return children, order
    first_rows, second_rows = 2 * crosses, 2 * crosses + 1
    x1, x2 = children[first_rows], children[second_rows]
    a = rng.random(x1.shape)
    difference = x1 - x2
    # x2 + a (x1 - x2) == a x1 + (1 - a) x2, and is exactly x2 where the parents agree.
    y1 = x2 + a * difference
    y2 = x1 - a * difference
    low, high = np.minimum(x1, x2), np.maximum(x1, x2)
    children[first_rows] = np.clip(y1, low, high)
    children[second_rows] = np.clip(y2, low, high)
    return children, order


def nonuniform_delta(t: float, generations: float, z: np.ndarray, r: np.ndarray, nonuniformity: float) -> np.ndarray:
    """Michalewicz's non-uniform step ``Δ(t, z) = z (1 - r^((1 - t/T)^λ))``, in ``[0, z]``.

    It is ``z (1 - r)`` at ``t = 0`` (uniform over the range) and shrinks to exactly 0 at ``t = T``.
    """
    exponent = (1.0 - min(max(t / generations, 0.0), 1.0)) ** nonuniformity
    return z * (1.0 - np.power(r, exponent))


def nonuniform_mutation(population: np.ndarray, lower: np.ndarray, upper: np.ndarray, t: float, generations: float,
                        pm: float, nonuniformity: float, rng: np.random.Generator,
                        mode: str = "gene") -> tuple[np.ndarray, np.ndarray]:
    """The paper's non-uniform mutation (section 4.2), in place on a copy.

    A mutated gene ``k`` becomes ``x_k + Δ(t, b_k - x_k)`` or ``x_k - Δ(t, x_k - a_k)`` with equal
    probability (``rnd(2)``), ``[a_k, b_k]`` its bounds. The paper prints ``+ Δ(t, x_k - a_k)`` for the
    second case, which would step *above* ``x_k`` by up to ``x_k - a_k`` and leave the box; Michalewicz's
    operator, which the paper follows, subtracts, so the gene moves towards its lower bound. We subtract.

    ``mode="gene"`` (default): every gene mutates independently with probability ``pm``.
    ``mode="individual"``: every individual mutates with probability ``pm``, at one random gene ``k``
    (the literal reading of "the k-th gene is selected").

    Returns
    -------
    mutated : (M, D) ndarray
    mask : (M, D) bool ndarray
        Which genes were mutated.
    """
    m, d = population.shape
    mask = np.zeros((m, d), dtype=bool)
    if mode == "gene" and pm <= 0.05:
        # M·D independent Bernoulli(pm) draws, sampled as their Binomial count placed uniformly
        # without replacement: the same distribution, without M·D uniform draws (the hot spot).
        count = rng.binomial(m * d, pm)
        flat = np.sort(rng.choice(m * d, size=count, replace=False)) if count else np.zeros(0, dtype=np.int64)
        rows, cols = np.divmod(flat, d)
    elif mode == "gene":
        rows, cols = np.nonzero(rng.random((m, d)) < pm)
    elif mode == "individual":
        rows = np.flatnonzero(rng.random(m) < pm)
        cols = rng.integers(0, d, size=rows.size)
    else:
        raise ValueError(f"mutation: 'gene' or 'individual', got {mode!r}")
    mask[rows, cols] = True
    mutated = population.copy()
    if rows.size:
        x = mutated[rows, cols]
        upwards = rng.random(rows.size) < 0.5
        room = np.where(upwards, upper[cols] - x, x - lower[cols])
        step = nonuniform_delta(t, generations, room, rng.random(rows.size), nonuniformity)
        # Downwards the step is *subtracted* (x_k - Δ(t, x_k - a_k)); the paper prints "+", which would
        # move the gene up by as much as its distance to the lower bound and leave the box.
        mutated[rows, cols] = np.clip(np.where(upwards, x + step, x - step), lower[cols], upper[cols])
    return mutated, mask


def fitness_correlation(fitness_now: np.ndarray, fitness_before: np.ndarray) -> float:
    """The paper's correlation coefficient ``R = S_FiFj / (S_Fi S_Fj)`` of two aligned fitness vectors.

    Degenerate cases, where a standard deviation is zero: both constant → 1 (nothing changes between
    the generations: the population has converged); one constant → 0.
    """
    a = np.asarray(fitness_now, dtype=np.float64)
    b = np.asarray(fitness_before, dtype=np.float64)
    a = a - a.mean()
    b = b - b.mean()
    norm_a, norm_b = np.sqrt(a @ a), np.sqrt(b @ b)
    scale = max(np.abs(fitness_now).max(initial=0.0), np.abs(fitness_before).max(initial=0.0), 1e-300)
    flat_a, flat_b = norm_a <= 1e-12 * scale * np.sqrt(a.size), norm_b <= 1e-12 * scale * np.sqrt(b.size)
    if flat_a and flat_b:
        return 1.0
    if flat_a or flat_b:
        return 0.0
    return float(np.clip((a @ b) / (norm_a * norm_b), -1.0, 1.0))


@dataclass(frozen=True)
class AdaptationRule:
    """Constants of the adaptive Pc/Pm rule (paper section 4.3); see :func:`adapt_probabilities`."""

    pc0: float = 0.6
    pm0: float = 0.02
    pc_step: float = 0.05
    pm_step: float = 0.01
    pc_max: float = 0.95
    pm_max: float = 0.2
    drop_threshold: float = 0.05
    rise_threshold: float = 0.05


def adapt_probabilities(t: float, generations: float, r_before: float, r_now: float, pc: float, pm: float,
                        rule: AdaptationRule) -> tuple[float, float]:
    """One step of the paper's adaptation of the crossover and mutation probabilities (section 4.3).

    ``t`` is the generation about to be bred. First half (``t < T/2``): if the correlation fell by more
    than ``drop_threshold`` (``r_before - r_now > drop_threshold``), ``pc += pc_step`` (capped at
    ``pc_max``), else ``pc = pc0``; ``pm`` stays ``pm0``. Second half: if the correlation rose by more
    than ``rise_threshold``, ``pm += pm_step`` (capped at ``pm_max``), else ``pm = pm0``; ``pc`` is
    back at ``pc0``. With no correlation yet (NaN) nothing changes.
    """
    if not (np.isfinite(r_before) and np.isfinite(r_now)):
        return pc, pm
    if t < generations / 2.0:
        if r_before - r_now > rule.drop_threshold:
            pc = min(pc + rule.pc_step, rule.pc_max)
        else:
            pc = rule.pc0
        return pc, rule.pm0
    if r_now - r_before > rule.rise_threshold:
        pm = min(pm + rule.pm_step, rule.pm_max)
    else:
        pm = rule.pm0
    return rule.pc0, pm


# -- the batched evolution-strategy step of the "paper+es" strategy (not the paper) -----------------
@dataclass
class DiagonalES:
    """State of a (μ/μ_w, λ) evolution strategy with a diagonal metric (sep-CMA-ES without rank-one).

    Used by ``strategy="paper+es"``: every generation ``λ`` samples ``m + σ s ⊙ z`` (``z ~ N(0, I)``)
    are evaluated in the *same* ``func`` call as the GA's children, and the mean moves to the
    log-weighted recombination of the best ``μ = λ/2`` of them. Recombining ``μ`` samples makes
    progress per generation grow about linearly with ``λ`` (for ``λ`` well below the dimension),
    where the best of ``λ`` perturbations of the elite grows only like ``sqrt(ln λ)`` -- so one
    large batched call replaces many small sequential ones. ``σ`` follows cumulative step-size
    adaptation (Hansen & Ostermeier 2001; ``step_rule="csa"``) or, by default, the median
    success rule (Ait ElHara, Auger & Hansen 2013; ``step_rule="msr"``: σ grows when more than
    half of this generation's samples beat the ``0.3 λ``-th best of the previous one), which needs
    no evolution path and so tolerates the mean being moved to the GA's elite or clipped at a bound.
    The per-gene scale ``s`` follows the diagonal rank-μ update (Ros & Hansen 2008) when
    ``adapt_scale`` is set.
    """

    mean: np.ndarray
    scale: np.ndarray
    sigma: float
    samples: int
    adapt_scale: bool = True
    step_rule: str = "msr"

    def __post_init__(self) -> None:
        n = self.mean.shape[0]
        self.mean = np.array(self.mean, dtype=np.float64)
        self.scale = np.array(self.scale, dtype=np.float64)
        mu = max(1, self.samples // 2)
        w = np.log(mu + 0.5) - np.log(np.arange(1, mu + 1))
        self.weights = w / w.sum()
        self.mu_eff = float(1.0 / np.sum(self.weights ** 2))
        self.c_sigma = (self.mu_eff + 2.0) / (n + self.mu_eff + 5.0)
        self.d_sigma = 1.0 + 2.0 * max(0.0, np.sqrt((self.mu_eff - 1.0) / (n + 1.0)) - 1.0) + self.c_sigma
        self.chi_n = np.sqrt(n) * (1.0 - 1.0 / (4.0 * n) + 1.0 / (21.0 * n * n))
        c_mu_full = min(1.0, 2.0 * (self.mu_eff - 2.0 + 1.0 / self.mu_eff) / ((n + 2.0) ** 2 + self.mu_eff))
        self.c_mu = min(1.0, max(0.0, c_mu_full * (n + 2.0) / 3.0)) if self.adapt_scale else 0.0
        self.path = np.zeros(n)
        if self.step_rule not in ("msr", "csa"):
            raise ValueError(f"es step rule: 'msr' or 'csa', got {self.step_rule!r}")
        self.previous_sorted = None          # msr: the previous generation's sorted sample energies
        self.success_average = 0.0           # msr: smoothed success measure in [-1, 1]
        self.mean_energy = np.inf
        self._z = None

    def ask(self, rng: np.random.Generator, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
        """``(1 + λ, D)`` rows: the current mean (so its energy is known), then the λ samples."""
        z = rng.standard_normal((self.samples, self.mean.shape[0]))
        trials = np.clip(self.mean + (self.sigma * self.scale) * z, lower, upper)
        # the step actually taken (after clipping) drives the update
        self._z = (trials - self.mean) / (self.sigma * self.scale)
        return np.vstack([self.mean[None], trials])

    def tell(self, energy: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> None:
        """Update mean, σ and scale from the energies of the rows :meth:`ask` returned."""
        self.mean_energy = float(energy[0])
        order = np.argsort(energy[1:], kind="stable")[: self.weights.size]
        z_w = self.weights @ self._z[order]
        self.mean = np.clip(self.mean + (self.sigma * self.scale) * z_w, lower, upper)
        if self.c_mu > 0:
            self.scale *= np.sqrt(1.0 - self.c_mu + self.c_mu * (self.weights @ self._z[order] ** 2))
        if self.step_rule == "csa":
            self.path = (1.0 - self.c_sigma) * self.path + np.sqrt(
                self.c_sigma * (2.0 - self.c_sigma) * self.mu_eff) * z_w
            self.sigma *= float(np.exp(min(1.0, (self.c_sigma / self.d_sigma)
                                           * (np.linalg.norm(self.path) / self.chi_n - 1.0))))
            return
        samples = np.sort(energy[1:])
        if self.previous_sorted is not None:
            n = self.mean.shape[0]
            reference = self.previous_sorted[int(0.3 * (samples.size - 1))]
            successes = int(np.sum(samples < reference))
            z = 2.0 / samples.size * (successes - (samples.size + 1) / 2.0)
            self.success_average = 0.7 * self.success_average + 0.3 * z
            self.sigma *= float(np.exp(self.success_average / (2.0 - 2.0 / n)))
        self.previous_sorted = samples

    def recentre(self, x: np.ndarray, energy: float) -> None:
        """Move the mean to a better point found elsewhere (the GA's elite)."""
        self.mean = np.array(x, dtype=np.float64)
        self.mean_energy = float(energy)


def axis_curvature_scale(evaluate: Callable[[np.ndarray], np.ndarray], x: np.ndarray, energy: float,
                         lower: np.ndarray, upper: np.ndarray, probe: np.ndarray) -> np.ndarray:
    """A per-dimension scale ``∝ 1/sqrt(∂²E/∂x_k²)`` at ``x`` from ONE batched call of ``2 D`` axis probes.

    The probes are ``x ± probe_k e_k`` (clipped to the box); ``energy`` is ``E(x)``. The scale is
    normalised to the probe's geometric mean and kept within ``[probe/30, 30 probe]`` (a flat or noisy
    direction keeps its probe scale), so it only re-weights the dimensions: a diagonal Newton metric.
    """
    d = x.shape[0]
    eye = np.eye(d)
    plus = np.minimum(x + eye * probe, upper)
    minus = np.maximum(x - eye * probe, lower)
    energies = np.asarray(evaluate(np.vstack([plus, minus])), np.float64)
    curv = diagonal_curvature(energies[:d], energies[d:], energy, np.diag(plus) - x, x - np.diag(minus))
    ok = np.isfinite(curv) & (curv > 0)
    if not ok.any():
        return probe.copy()
    raw = np.where(ok, 1.0 / np.sqrt(np.where(ok, curv, 1.0)), np.nan)
    log_gap = np.nanmean(np.log(raw[ok]) - np.log(probe[ok]))
    raw = np.where(ok, raw * np.exp(-log_gap), probe)
    return np.clip(raw, probe / 30.0, probe * 30.0)


def diagonal_curvature(energy_plus: np.ndarray, energy_minus: np.ndarray, energy_centre: float,
                       step_plus: np.ndarray, step_minus: np.ndarray) -> np.ndarray:
    """Second differences ``∂²E/∂x_k²`` from ``E(x + h⁺_k e_k)``, ``E(x - h⁻_k e_k)`` and ``E(x)``.

    Unequal steps (clipped at a bound) use the three-point formula
    ``2 [(E⁺ - E)/h⁺ + (E⁻ - E)/h⁻] / (h⁺ + h⁻)``; a zero step on one side leaves one-sided data,
    for which the curvature is unknown (NaN).
    """
    hp, hm = np.asarray(step_plus, np.float64), np.asarray(step_minus, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        curv = 2.0 * ((energy_plus - energy_centre) / hp + (energy_minus - energy_centre) / hm) / (hp + hm)
    curv[~((hp > 0) & (hm > 0)) | ~np.isfinite(curv)] = np.nan
    return curv
