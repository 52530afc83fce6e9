"""The photo term's noise from the information equality: how much the colour residuals say about the shape.

A likelihood whose noise scale is right has the *information equality*: the variance of its score (the
gradient of the negative log-likelihood, over repetitions of the noise) equals its curvature (Fisher's
information). For the colour term ``E_I = Σ_k |r_k|² / K`` weighted as ``E_I / λ``, the score of sample
point ``k`` is ``γ_k / λ`` with ``γ_k = (2/K) J_kᵀ r_k`` (``J_k = ∂r_k/∂x``), and the Gauss–Newton
curvature is ``H / λ`` with ``H = (2/K) Σ_k J_kᵀ J_k``. The noise scale at which the two agree is

    ``λ = tr B / tr H``,  ``B = Var(Σ_{k∈b} γ_k)`` summed over blocks ``b`` of the face,

the score variance measured across blocks several correlation lengths wide (so that their residuals
are close to independent; inside a block the correlation is kept, whatever its form). That is the
sandwich (Godambe) information set equal to the model's: the photo counts for what its residuals'
*fluctuation along the parameters* says, not for what their number or their correlation area says.
For white noise of variance ``σ²`` per channel it is ``2σ²/K``, the exact Gaussian likelihood of the
K points. Unlike ``λ = 2σ²/N_eff`` (the correlation area, :meth:`Objective.residual_noise`) it is not
discounted by a misfit that spans the face without moving along the shape (a light or albedo
mismatch), and it is raised by a misfit that pulls the face's regions in different shape
directions (a misspecified image model). It is measured along the shape coefficients (identity and
expression): what the photo term is there to inform.
"""

from __future__ import annotations

import numpy as np

from ._formation import colour_jacobian

__all__ = ["score_noise", "block_scale"]

#: Block side in correlation lengths (``ℓ`` of :meth:`Objective.residual_noise`): at ``2ℓ`` neighbouring
#: blocks' residuals are nearly independent while the face still holds tens of blocks.
BLOCK_LENGTHS = 2.0

#: Fewest blocks for a score variance (below it the correlation-area estimate is kept).
MIN_BLOCKS = 8


def score_noise(objective, x_full: np.ndarray, length_px: float, *, block_lengths: float | None = None,
                columns: np.ndarray | None = None) -> dict:
    """``λ = tr B / tr H`` of the colour term at ``x_full`` (see the module docstring).

    Parameters
    ----------
    objective : Objective
        One photo's objective, at the blur the noise is measured at.
    x_full : (D,) array
    length_px : float
        The residuals' correlation length ``ℓ`` (px); blocks are ``block_lengths · ℓ`` wide.
    block_lengths : float, optional
        Default :data:`BLOCK_LENGTHS`.
    columns : array of int, optional
        The parameters the score is measured along (default: the shape block, identity and
        expression).

    Returns
    -------
    dict
        ``lambda`` (None when fewer than :data:`MIN_BLOCKS` blocks or no shape parameter),
        ``blocks``, ``block_px``, ``trace_b``, ``trace_h``.
    """
    cols = np.arange(objective.ns) if columns is None else np.asarray(columns, np.int64)
    side = max(float(BLOCK_LENGTHS if block_lengths is None else block_lengths) * float(length_px), 2.0)
    out = {"lambda": None, "blocks": 0, "block_px": side, "trace_b": 0.0, "trace_h": 0.0}
    if len(cols) == 0 or not np.isfinite(side):
        return out
    r, valid, J = colour_jacobian(objective, x_full, cols)            # (3, K), (K,), (3, K, n)
    u, v, _, _ = objective.energy_and_gradient(x_full, _residuals=True)
    out.update(block_scale(u[valid], v[valid], r[:, valid], J[:, valid], objective.K, side))
    return out


def block_scale(u: np.ndarray, v: np.ndarray, r: np.ndarray, J: np.ndarray, K: int, side: float) -> dict:
    """``tr B / tr H`` of ``E_I = Σ|r|²/K`` from the visible points' positions ``u, v`` (px), residuals
    ``r`` (3, k) and Jacobian ``J = ∂r/∂x`` (3, k, n), blocks ``side`` px wide (:func:`score_noise`)."""
    out = {"lambda": None, "blocks": 0, "trace_b": 0.0, "trace_h": 0.0}
    if r.shape[1] == 0:
        return out
    gamma = (2.0 / K) * np.einsum("ck,ckn->kn", r, J)                 # each point's score of E_I
    trace_h = (2.0 / K) * float(np.einsum("ckn,ckn->", J, J))
    cells = np.stack([np.floor(u / side), np.floor(v / side)], 1).astype(np.int64)
    _, block = np.unique(cells, axis=0, return_inverse=True)
    block = block.ravel()
    nb = int(block.max()) + 1
    out.update(blocks=nb, trace_h=trace_h)
    if nb < MIN_BLOCKS or trace_h <= 0:
        return out
    S = np.zeros((nb, J.shape[2]))
    np.add.at(S, block, gamma)
    S -= S.mean(0)                                   # the blocks' common pull is balanced by the other terms
    trace_b = float(np.sum(S * S)) * nb / (nb - 1)
    out.update(trace_b=trace_b, **{"lambda": trace_b / trace_h if trace_b > 0 else None})
    return out
