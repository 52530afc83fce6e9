"""The genetic operators of the paper's improved GA (Wang et al. 2007, section 4), vectorised.

Each operator works on a whole population, ``(M, D)`` float64, with no per-individual Python loop.
They are public within the package so that the tests can drive them directly.
"""

from __future__ import annotations

from dataclasses import dataclass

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
