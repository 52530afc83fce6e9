"""An identity free of expression: each registered scan's expression estimated and removed before PCA.

The prototype scans show their people with whatever expression they had at the scanner (153 of the
180 with the mouth open), and there is one scan per person, so a PCA of the scans as they are puts the
expression into the identity: its first components open and close the mouth. What separates the two
here is what is known about a face at rest — its lips touch — and the expression space, which comes
from elsewhere (ICT-FaceKit, :mod:`._expressions`). For every scan ``x_i`` (after Procrustes) the model

    x_i = μ + n_i + d̄ + X e_i,     n_i ~ N(0, s² I),  e_i ~ N(0, I),  lip gaps of μ + n_i ~ N(0, τ²)

(``X``: the expression components in mm per σ, ``d̄``: the expression prior's mean displacement, so
``X e`` is an expression relative to it and ``d̄ + X e`` relative to the neutral face; ``μ + n_i``: the
scan's neutral face, its departure from the neutral mean ``μ`` treated as isotropic noise of variance
``s²`` per coordinate) gives each scan's MAP expression ``e_i`` in closed form; ``μ`` and ``s²`` are
re-estimated from the neutralised scans for :data:`EM_ROUNDS` rounds (an EM: no constant is set by
hand but ``τ``, the rest gap's spread, the same 1 mm that
:meth:`~engine.model.MorphableModel.neutral_expression` uses). The neutral scans ``x_i − d̄ − X e_i``
go through Procrustes and PCA again: the model's mean is a face at rest and ``e = 0`` the neutral
expression.
"""

from __future__ import annotations

import numpy as np

__all__ = ["INNER_LIP_PAIRS", "lip_gaps", "lip_gap_per_sigma", "scan_expressions", "REST_GAP_SD_MM"]

#: the inner lips' upper/lower landmark pairs (iBUG 62/68, 63/67, 64/66, 1-based), as 0-based index pairs
INNER_LIP_PAIRS = ((61, 67), (62, 66), (63, 65))
#: lips at rest touch: the rest gap's spread (mm), as for the fit's neutral expression (_format.neutral_expression)
REST_GAP_SD_MM = 1.0
#: EM rounds: the noise level settles after the first; the neutral mean's lips still close slowly (docs/model.md)
EM_ROUNDS = 8


def lip_gaps(shapes: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    """The inner lips' three upper−lower height differences ``(..., 3)`` (mm, y up) of shapes ``(..., N, 3)``."""
    up = np.asarray(landmarks)[[p[0] for p in INNER_LIP_PAIRS]]
    low = np.asarray(landmarks)[[p[1] for p in INNER_LIP_PAIRS]]
    s = np.asarray(shapes, np.float64)
    return s[..., up, 1] - s[..., low, 1]


def lip_gap_per_sigma(basis: np.ndarray, std: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    """How far +1σ of each component ``(K, N, 3)`` opens the inner lips: the mean of the three pairs' gap
    change, mm per σ ``(K,)``."""
    return lip_gaps(np.asarray(basis, np.float64) * np.asarray(std, np.float64)[:, None, None],
                    landmarks).mean(-1)


def scan_expressions(shapes: np.ndarray, landmarks: np.ndarray, expression: np.ndarray,
                     mean_displacement: np.ndarray, *, rounds: int = EM_ROUNDS,
                     rest_gap_sd: float = REST_GAP_SD_MM) -> tuple[np.ndarray, dict]:
    """Every scan's MAP expression under the model of the module docstring.

    Parameters
    ----------
    shapes : (n, N, 3) array
        The registered scans after Procrustes (model frame, mm).
    landmarks : (68,) int array
        Landmark vertex ids.
    expression : (E, N, 3) array
        Expression components in mm per σ (``basis × std``).
    mean_displacement : (N, 3) array
        The expression prior's mean displacement from the neutral face (``d̄``).
    rounds : int
        EM rounds on ``μ`` and ``s²``.
    rest_gap_sd : float
        ``τ``, mm.

    Returns
    -------
    coefficients (n, E) in σ units, and a record: the noise level per round, the neutral mean's lip gaps.
    """
    x = np.asarray(shapes, np.float64)
    n, nv, _ = x.shape
    e_count = len(expression)
    X = np.asarray(expression, np.float64).reshape(e_count, -1)               # (E, 3N)
    d = np.asarray(mean_displacement, np.float64).reshape(-1)
    flat = x.reshape(n, -1) - d                                              # the scans less the prior's mean expression
    A = lip_gaps(np.asarray(expression, np.float64), landmarks).T            # (3, E) mm per σ
    gaps = lip_gaps(x, landmarks) - lip_gaps(np.asarray(mean_displacement, np.float64), landmarks)  # (n, 3)
    xx, lip_normal = X @ X.T, A.T @ A / rest_gap_sd ** 2
    mu = flat.mean(0)
    s2 = float(np.mean((flat - mu) ** 2))
    record = {"noise_sd_mm": []}
    coeffs = np.zeros((n, e_count))
    for _ in range(max(1, int(rounds))):
        # MAP of e_i: (XXᵀ/s² + AᵀA/τ² + I) e = X(r_i)/s² + Aᵀ gap_i/τ²: one solve for every scan
        lhs = xx / s2 + lip_normal + np.eye(e_count)
        rhs = (flat - mu) @ X.T / s2 + gaps @ A / rest_gap_sd ** 2
        coeffs = np.linalg.solve(lhs, rhs.T).T
        neutral = flat - coeffs @ X
        mu = neutral.mean(0)
        s2 = float(np.mean((neutral - mu) ** 2))
        record["noise_sd_mm"].append(round(float(np.sqrt(s2)), 4))
    record["neutral_mean_lip_gaps_mm"] = np.round(lip_gaps(mu.reshape(nv, 3), landmarks), 3).tolist()
    return coeffs, record
