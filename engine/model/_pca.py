"""PCA of registered faces (shapes after Procrustes, or colours).

SVD of the centred data matrix ``X − X̄`` (n × 3N), so the basis rows are unit-norm and mutually
orthogonal and ``std = singular value / sqrt(n − 1)``; at most ``n − 1`` components are meaningful.

The prior of a face the model has not seen is not the training set's own spread: a sample PCA fits its
trailing components to the training faces, so a new face's projection on them differs in variance from
theirs. ``prior="out-of-sample"`` measures it: each face is held out in turn, projected on the leading
components of the PCA of the others, and the mean of its squared projections, rank by rank, made
non-increasing by isotonic regression (the pool-adjacent-violators algorithm: no smoothing constant), is
the component's variance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import isotonic_regression

#: How a component's standard deviation is measured: the training faces' own spread, or a held-out face's.
PRIORS = ("sample", "out-of-sample")


@dataclass
class PcaResult:
    """Mean, unit-norm basis ``(K, N, 3)``, standard deviations ``(K,)`` (the prior's) and total variance;
    ``sample_std``: the training faces' own standard deviations, ``prior``: which of the two ``std`` is."""

    mean: np.ndarray
    basis: np.ndarray
    std: np.ndarray
    total_variance: float
    sample_std: np.ndarray | None = None
    prior: str = "sample"


def out_of_sample_variance(data: np.ndarray, n_components: int) -> np.ndarray:
    """Each rank's variance for a face outside the training set, by leave-one-out: ``(k,)``.

    Face ``i`` is projected on the ``k`` leading unit components of the PCA of the other ``n − 1``
    faces; the result is the mean over ``i`` of the squared projections, rank by rank. Everything is
    computed from the ``n × n`` Gram matrix (``n`` eigendecompositions of ``(n−1) × (n−1)`` matrices),
    never from the ``3N`` columns again. Ranks the held-out PCAs cannot reach (``k ≥ n − 2``) repeat
    the last one measured.
    """
    X = np.asarray(data, np.float64).reshape(len(data), -1)
    n = len(X)
    k = int(n_components)
    if n < 3:
        raise ValueError(f"an out-of-sample prior needs at least 3 faces, got {n}")
    gram = X @ X.T
    reach = min(k, n - 2)
    total = np.zeros(reach)
    centre = np.eye(n - 1) - 1.0 / (n - 1)
    for i in range(n):
        keep = np.arange(n) != i
        others = gram[np.ix_(keep, keep)]
        w, v = np.linalg.eigh(centre @ others @ centre)     # the others' centred Gram: their PCA
        w, v = w[::-1][:reach], v[:, ::-1][:, :reach]
        # (C (x_i − μ)) with C the others' centred rows, from inner products only
        b = centre @ (gram[keep, i] - others.mean(1))
        total += (v.T @ b) ** 2 / np.maximum(w, 1e-300)
    var = total / n
    return np.concatenate([var, np.full(k - reach, var[-1])])


def pca(data: np.ndarray, n_components: int, prior: str = "sample") -> PcaResult:
    """PCA of ``data (n, N, 3)`` by SVD of the centred data matrix.

    Keeps ``min(n_components, n − 1)`` components (and no more than the data's rank allows).
    ``prior="out-of-sample"`` sets ``std`` to each rank's leave-one-out spread
    (:func:`out_of_sample_variance`), non-increasing by isotonic regression; ``sample_std`` keeps the
    training faces' own.
    """
    if prior not in PRIORS:
        raise ValueError(f"prior must be one of {PRIORS}, got {prior!r}")
    data = np.asarray(data, np.float64)
    n = len(data)
    if n < 2:
        raise ValueError(f"PCA needs at least 2 faces, got {n}")
    if n_components < 1:
        raise ValueError(f"n_components must be at least 1, got {n_components}")
    mean = data.mean(0)
    centred = (data - mean).reshape(n, -1)
    _, sing, vt = np.linalg.svd(centred, full_matrices=False)
    k = min(int(n_components), n - 1, len(sing))
    variances = sing ** 2 / (n - 1)
    total = float(np.sum(variances))
    # a deterministic sign: the largest-magnitude entry of each component is positive
    flip = np.sign(vt[np.arange(len(vt)), np.argmax(np.abs(vt), axis=1)])
    vt = vt * np.where(flip == 0, 1.0, flip)[:, None]
    sample_std = np.sqrt(variances[:k])
    std = sample_std
    if prior == "out-of-sample":
        if n < 3:
            raise ValueError(f"prior='out-of-sample' needs at least 3 faces, got {n}")
        held_out = isotonic_regression(out_of_sample_variance(data, k), increasing=False).x
        std = np.sqrt(np.maximum(held_out, 1e-12 * sample_std[0] ** 2))
    return PcaResult(mean=mean, basis=vt[:k].reshape(k, *mean.shape), std=std, total_variance=total,
                     sample_std=sample_std, prior=prior)


__all__ = ["PcaResult", "pca", "out_of_sample_variance", "PRIORS"]
