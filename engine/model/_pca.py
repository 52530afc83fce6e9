"""PCA of registered faces (shapes after Procrustes, or colours).

SVD of the centred data matrix ``X − X̄`` (n × 3N), so the basis rows are unit-norm and mutually
orthogonal and ``std = singular value / sqrt(n − 1)``; at most ``n − 1`` components are meaningful.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class PcaResult:
    """Mean, unit-norm basis ``(K, N, 3)``, standard deviations ``(K,)`` and total variance."""

    mean: np.ndarray
    basis: np.ndarray
    std: np.ndarray
    total_variance: float


def pca(data: np.ndarray, n_components: int) -> PcaResult:
    """PCA of ``data (n, N, 3)`` by SVD of the centred data matrix.

    Keeps ``min(n_components, n − 1)`` components (and no more than the data's rank allows).
    """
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
    return PcaResult(mean=mean, basis=vt[:k].reshape(k, *mean.shape), std=np.sqrt(variances[:k]),
                     total_variance=total)


__all__ = ["PcaResult", "pca"]
