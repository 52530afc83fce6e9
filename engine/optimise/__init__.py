"""Generic optimisers for the fit: the paper's improved GA and Blanz & Vetter's stochastic gradient descent.

Both are face-agnostic box-constrained minimisers in the style of :mod:`scipy.optimize`:

- :class:`GeneticOptimizer` / :func:`genetic_minimize` -- Wang et al. (2007) section 4: the objective
  ``func(X (P, D)) -> (P,)`` is called once per generation with the whole population.
- :class:`StochasticGradientDescent` / :func:`sgd_minimize` -- Blanz & Vetter (1999): ``func_grad(x, rng)
  -> (E, grad)`` on a fresh random subset per call, per-group step sizes found by trial, divergence
  detection with backtracking.

Results are :class:`scipy.optimize.OptimizeResult` with ``x, fun, nit, nfev, success, status, message,
history, seconds``; ``status`` is 0 (iteration cap), 1 (stopped by callback) or 2 (time limit).
"""

from ._common import STATUS_CALLBACK, STATUS_COMPLETED, STATUS_TIME_LIMIT
from ._ga import STRATEGIES, GeneticOptimizer, genetic_minimize
from ._sgd import STATUS_DIVERGED, StochasticGradientDescent, sgd_minimize

__all__ = ["GeneticOptimizer", "genetic_minimize", "STRATEGIES",
           "StochasticGradientDescent", "sgd_minimize",
           "STATUS_COMPLETED", "STATUS_CALLBACK", "STATUS_TIME_LIMIT", "STATUS_DIVERGED"]
