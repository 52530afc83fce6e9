"""Benchmark of the generic optimisers on standard test functions (``python -m engine.bench.optimise``).

1. GA overhead: wall time per generation spent *outside* the objective, in µs per individual
   (selection + crossover + mutation + elitism + adaptation + bookkeeping), at the face fit's sizes.
2. GA convergence: best E after a fixed budget on the shifted sphere, Rastrigin and a 1:1000
   ellipsoid in 10 and 230 dimensions, for the paper's GA and its variants (no adaptation, the
   per-generation C_max, the correlation alignments, ``paper+local``), over several seeds, with
   random search on the same budget as the floor any optimiser must beat. Every variant gets the
   same number of evaluations (``paper+local`` runs fewer generations to pay for its local steps).
3. SGD: excess E over the least-squares optimum on a noisy quadratic (random subsets), with and
   without ``full_func``, from the automatic step and from a step 10^5 too large; backtracks.

Prints markdown tables and writes ``bench/results/optimise.json``. ``--quick`` uses fewer seeds.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from scipy.optimize import Bounds

from engine._paths import PROJECT_DIR
from engine.optimise import genetic_minimize, sgd_minimize

BOX_HALF_WIDTH = 5.12


def test_functions(dim: int) -> dict:
    shift = np.linspace(-2.0, 2.5, dim)
    weights = np.logspace(0, 3, dim) / 1000.0 * 10   # ellipsoid, conditioning 1:1000

    def sphere(X):
        return np.sum((X - shift) ** 2, axis=1)

    def rastrigin(X):
        Z = X - shift / 2
        return 10.0 * dim + np.sum(Z ** 2 - 10.0 * np.cos(2 * np.pi * Z), axis=1)

    def ellipsoid(X):
        return np.sum(weights * (X - shift) ** 2, axis=1)

    return {"sphere": sphere, "rastrigin": rastrigin, "ellipsoid": ellipsoid}


GA_VARIANTS = {
    "paper (default)": {},
    "paper, adaptive=False": {"adaptive": False},
    "paper, alignment=sorted": {"correlation_alignment": "sorted"},
    "paper, alignment=index": {"correlation_alignment": "index"},
    "paper, mutation=individual pm=0.5": {"mutation": "individual", "pm": 0.5},
    "paper+local": {"strategy": "paper+local"},
    "c_max=generation": {"c_max": "generation"},
    "c_max=generation, paper+local": {"c_max": "generation", "strategy": "paper+local"},
    "paper+local, local_steps=10, local_samples=3": {"strategy": "paper+local", "local_steps": 10,
                                                     "local_samples": 3},
    "c_max=generation, paper+local, local_steps=10, local_samples=3": {
        "c_max": "generation", "strategy": "paper+local", "local_steps": 10, "local_samples": 3},
}


def generations_for_budget(options: dict, population: int, evaluations: int) -> int:
    """Generations T so that the run uses about ``evaluations`` (a fair comparison of strategies)."""
    per_generation = population
    if options.get("strategy") == "paper+local":
        per_generation += options.get("local_steps", 1) * options.get("local_samples", max(2, population // 10))
    return max(2, int(round(evaluations / per_generation)))


def ga_overhead(population: int, dim: int, generations: int, strategy: str, repeats: int = 3) -> dict:
    """µs per individual per generation outside the objective (best of ``repeats``), as wall time and
    as this process's CPU time (robust when other processes share the cores)."""
    shift = np.linspace(-1, 1, dim)
    spent = {"wall": 0.0, "cpu": 0.0}

    def objective(X):
        wall, cpu = time.perf_counter(), time.process_time()
        energy = np.einsum("pd,pd->p", X - shift, X - shift)
        spent["wall"] += time.perf_counter() - wall
        spent["cpu"] += time.process_time() - cpu
        return energy

    box = Bounds(np.full(dim, -3.0), np.full(dim, 3.0))
    best = {"wall": np.inf, "cpu": np.inf}
    for seed in range(repeats):
        spent.update(wall=0.0, cpu=0.0)
        wall, cpu = time.perf_counter(), time.process_time()
        result = genetic_minimize(objective, box, population_size=population, generations=generations, rng=seed,
                                  strategy=strategy)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        individuals = result.nit * population
        best["wall"] = min(best["wall"], (wall - spent["wall"]) / individuals * 1e6)
        best["cpu"] = min(best["cpu"], (cpu - spent["cpu"]) / individuals * 1e6)
    return best


def random_search(func, dim: int, evaluations: int, seed: int, chunk: int = 10_000) -> float:
    rng = np.random.default_rng(seed)
    best = np.inf
    for start in range(0, evaluations, chunk):
        n = min(chunk, evaluations - start)
        best = min(best, float(func(rng.uniform(-BOX_HALF_WIDTH, BOX_HALF_WIDTH, (n, dim))).min()))
    return best


def ga_convergence(dim: int, population: int, generations: int, seeds: int) -> list[dict]:
    box = Bounds(np.full(dim, -BOX_HALF_WIDTH), np.full(dim, BOX_HALF_WIDTH))
    rows = []
    for fname, func in test_functions(dim).items():
        initial = [float(func(np.random.default_rng(s).uniform(-BOX_HALF_WIDTH, BOX_HALF_WIDTH,
                                                               (population, dim))).min()) for s in range(seeds)]
        rows.append({"dim": dim, "function": fname, "variant": "best of the initial population",
                     "median": float(np.median(initial)), "min": min(initial), "max": max(initial), "seconds": 0.0})
        rs = [random_search(func, dim, population * generations, s) for s in range(seeds)]
        rows.append({"dim": dim, "function": fname, "variant": "random search, same budget",
                     "median": float(np.median(rs)), "min": min(rs), "max": max(rs), "seconds": 0.0})
        for vname, options in GA_VARIANTS.items():
            values, seconds = [], []
            variant_generations = generations_for_budget(options, population, population * generations)
            for s in range(seeds):
                result = genetic_minimize(func, box, population_size=population, generations=variant_generations,
                                          rng=s, **options)
                values.append(result.fun)
                seconds.append(result.seconds)
            rows.append({"dim": dim, "function": fname, "variant": vname, "median": float(np.median(values)),
                         "min": float(min(values)), "max": float(max(values)), "seconds": float(np.mean(seconds))})
    return rows


class NoisyLeastSquares:
    def __init__(self, seed: int, dim: int = 50, rows: int = 1000, batch: int = 100):
        rs = np.random.default_rng(seed)
        self.A = rs.standard_normal((rows, dim)) * np.logspace(0, 1.5, dim)
        self.b = self.A @ rs.uniform(-1, 1, dim) + 0.3 * rs.standard_normal(rows)
        self.x_star = np.linalg.lstsq(self.A, self.b, rcond=None)[0]
        self.rows, self.batch = rows, batch

    def func_grad(self, x, rng):
        idx = rng.choice(self.rows, self.batch, replace=False)
        residual = self.A[idx] @ x - self.b[idx]
        scale = self.rows / self.batch
        return scale * float(residual @ residual), 2 * scale * self.A[idx].T @ residual

    def full(self, X):
        residual = X @ self.A.T - self.b
        return np.einsum("pr,pr->p", residual, residual)


def sgd_runs(seeds: int, iterations: int = 1000) -> list[dict]:
    rows = []
    for label, options in [("auto step, full_func", {"full": True}), ("auto step, stochastic only", {"full": False}),
                           ("step 1e3 (1e5 too large), full_func", {"full": True, "step_sizes": 1e3}),
                           ("step 1e3 (1e5 too large), stochastic only", {"full": False, "step_sizes": 1e3})]:
        excess, backtracks, relative, seconds = [], [], [], []
        for s in range(seeds):
            problem = NoisyLeastSquares(s)
            dim = problem.x_star.size
            x0 = np.zeros(dim)
            e_star, e0 = problem.full(problem.x_star[None])[0], problem.full(x0[None])[0]
            result = sgd_minimize(problem.func_grad, x0, Bounds(np.full(dim, -10.0), np.full(dim, 10.0)),
                                  full_func=problem.full if options["full"] else None,
                                  groups=np.arange(dim) // 10, iterations=iterations, rng=s,
                                  step_sizes=options.get("step_sizes"))
            e_end = problem.full(result.x[None])[0]
            excess.append(float(e_end - e_star))
            relative.append(float((e_end - e_star) / (e0 - e_star)))
            backtracks.append(int(result.backtracks))
            seconds.append(result.seconds)
        rows.append({"variant": label, "excess_median": float(np.median(excess)), "excess_max": float(max(excess)),
                     "relative_median": float(np.median(relative)), "backtracks": backtracks,
                     "seconds": float(np.mean(seconds))})
    return rows


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer seeds and dimensions")
    parser.add_argument("--overhead-only", action="store_true", help="only the GA overhead table")
    parser.add_argument("--out", type=Path, default=PROJECT_DIR / "bench" / "results" / "optimise.json")
    args = parser.parse_args(argv)
    seeds = 3 if args.quick else 5
    report: dict = {"note": "2-core machine shared with other agents: timings are indicative"}

    print("## GA overhead outside the objective (µs per individual per generation)\n")
    print("| P | D | strategy | µs / individual (CPU) | µs / individual (wall) | µs / generation (CPU) |\n"
          "|---|---|---|---|---|---|")
    overhead = []
    for population, dim in [(100, 230), (60, 230), (100, 10)]:
        for strategy in ("paper", "paper+local"):
            us = ga_overhead(population, dim, 200, strategy)
            overhead.append({"population": population, "dim": dim, "strategy": strategy,
                             "us_per_individual_cpu": us["cpu"], "us_per_individual_wall": us["wall"]})
            print(f"| {population} | {dim} | {strategy} | {us['cpu']:.2f} | {us['wall']:.2f} | "
                  f"{us['cpu'] * population:.0f} |")
    report["overhead"] = overhead
    if args.overhead_only:
        return report

    convergence = []
    sizes = [(10, 100, 300)] if args.quick else [(10, 100, 300), (230, 60, 240)]
    for dim, population, generations in sizes:
        print(f"\n## GA best E, D = {dim}, P = {population}, T = {generations} "
              f"({population * generations} evaluations), {seeds} seeds: median [min, max]\n")
        rows = ga_convergence(dim, population, generations, seeds)
        convergence += rows
        functions = list(dict.fromkeys(r["function"] for r in rows))
        print("| variant | " + " | ".join(functions) + " |\n|---|" + "---|" * len(functions))
        for variant in dict.fromkeys(r["variant"] for r in rows):
            cells = []
            for fname in functions:
                r = next(r for r in rows if r["variant"] == variant and r["function"] == fname)
                cells.append(f"{r['median']:.3g} [{r['min']:.3g}, {r['max']:.3g}]")
            print(f"| {variant} | " + " | ".join(cells) + " |")
    report["convergence"] = convergence

    print(f"\n## SGD on a noisy 50-D least-squares problem (1000 rows, 100 per iteration, 1000 iterations), "
          f"{seeds} seeds\n")
    print("| variant | excess E median | excess E max | (E-E*)/(E0-E*) median | backtracks | s / run |\n"
          "|---|---|---|---|---|---|")
    sgd = sgd_runs(seeds)
    for r in sgd:
        print(f"| {r['variant']} | {r['excess_median']:.3g} | {r['excess_max']:.3g} | {r['relative_median']:.2e} | "
              f"{r['backtracks']} | {r['seconds']:.2f} |")
    report["sgd"] = sgd

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    print(f"\nwrote {args.out}")
    return report


if __name__ == "__main__":
    main()
