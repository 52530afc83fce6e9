"""The photo term's robust likelihood: the colour model's misfit bounded per block of the face.

A real photo's misfit is not in single points but in *regions*: a beard or stubble, make-up, a
cast shadow, skin the colour model has no component for, spanning tens of correlation lengths.
A point-wise robust likelihood does not single it out (each of the region's points is only
moderately off). The block M-estimator (:func:`block_photo_weights`) bounds the pull of every
block of the face (the score estimator's blocks, two correlation lengths wide, whose residuals are
nearly independent): Huber's weight ``min(1, k s / ‖r_b‖)`` on the block's RMS residual ``‖r_b‖``,
with ``s`` the median point's block RMS and Huber's ``k = 1.345``. No block then pulls harder than one
at ``k`` times the typical misfit, however badly the colour model explains it (a region of many blocks
still adds up: the bound is per block).

Photos taken at one moment tell the two apart (:func:`shared_albedo_weights`): where the colour model is
wrong about the skin, it is wrong in the same way in every photo, while the photos' noise is their own.
At a surface point both cameras see, the two photos' residuals are ``r_q = δ + e_q`` (``δ`` the albedo
the colour model misses, ``e_q`` each photo's noise), so over a block ``τ² = E[r_a·r_b]`` estimates
``|δ|²`` and ``σ² = E[|r_a − r_b|²]/2`` the noise. A point's residual then has variance ``σ² + τ_b²``,
and the block's colour terms weigh ``σ²/(σ² + τ_b²)`` of a point the model explains: a beard the
model has no component for stops pulling the shape, and the photos' agreement with each other
(:mod:`engine.objective._consistency`) is what the shape answers to there.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..objective import BLOCK_LENGTHS

__all__ = ["block_photo_weights", "shared_albedo_weights"]

#: Fewest points of a block seen by both cameras for its albedo error to be estimated (else weight 1).
MIN_SHARED_POINTS = 3

#: Huber's tuning constant (95 % efficiency under Gaussian noise, Huber 1964): a block whose RMS
#: residual is above ``HUBER_K`` times the typical block's pulls no harder than one at that bound.
HUBER_K = 1.345


def block_photo_weights(objective, x_full: np.ndarray, block_lengths: float | None = None) -> dict:
    """Set the objective's point weights to the block M-estimator's (Huber) weights at ``x_full``.

    The face's visible points are grouped into square blocks ``block_lengths`` correlation lengths
    wide (default the score estimator's, :data:`engine.objective.BLOCK_LENGTHS`; the
    correlation length from :meth:`Objective.residual_noise`); a block with RMS residual ``z``
    times the median point's block RMS gets the weight ``min(1, HUBER_K / z)`` for all its points.
    The residuals are taken unweighted on the objective's current points and blur; the weights are
    scaled to mean 1 over the visible points (the energy keeps its level beside the penalty of the
    invisible ones); invisible points
    keep 1. Returns the E-step's figures.
    """
    objective.set_point_weights(None)
    stats = objective.residual_noise(x_full)
    u, v, res, valid = objective.energy_and_gradient(x_full, _residuals=True)
    if int(valid.sum()) < 50 or not np.isfinite(stats["length_px"]):
        return {"likelihood": "gaussian", "reason": "fewer than 50 visible points"}
    side = max(float(BLOCK_LENGTHS if block_lengths is None else block_lengths) * stats["length_px"], 2.0)
    d = np.sum(res[:, valid] ** 2, 0)
    cells = np.stack([np.floor(u[valid] / side), np.floor(v[valid] / side)], 1).astype(np.int64)
    _, block = np.unique(cells, axis=0, return_inverse=True)
    block = block.ravel()
    count = np.bincount(block).astype(np.float64)
    rms = np.sqrt(np.bincount(block, d) / count)
    typical = float(np.median(rms[block]))            # the median point's block: big blocks count more
    if not typical > 0:
        return {"likelihood": "gaussian", "reason": "no residual"}
    w_block = np.minimum(1.0, HUBER_K * typical / np.maximum(rms, 1e-300))
    w_vis = w_block[block]
    w_vis = w_vis / w_vis.mean()
    w = np.ones(objective.K)
    w[valid] = w_vis
    objective.set_point_weights(w)
    return {"likelihood": "blocks", "blocks": int(len(count)), "block_px": side,
            "downweighted": float(np.mean(w_block[block] < 1.0)), "weight_min": float(w_block.min()),
            "evidence_kept": float(np.mean(w_block[block]))}


def shared_albedo_weights(multi, x_full: np.ndarray, length_px: float, block_lengths: float | None = None) -> list[dict]:
    """Scale both photos' point weights of every photo-consistency pair by ``σ²/(σ² + τ_b²)`` (see the
    module docstring) at ``x_full``; returns per pair what was found.

    Blocks are photo ``a``'s, ``block_lengths`` (default the score estimator's) correlation lengths
    ``length_px`` wide, and ``τ²``, ``σ²`` are measured on every one of ``a``'s points that ``b`` sees;
    ``σ²`` is the median block's noise. Photo ``b``'s points take the factor of the nearest of those
    points on the face (none within reach: 1). A photo in several pairs (the first, which every later
    photo is compared with) takes the mean of its pairs' factors: each pair estimates the same one.
    """
    side = max(float(BLOCK_LENGTHS if block_lengths is None else block_lengths) * float(length_px), 2.0)
    out = []
    factors: dict[int, list[np.ndarray]] = {}           # per photo, one per-point factor per pair it is in
    for term, (a, b), _ in multi.consistency:
        if len(term.seen_by_both) < MIN_SHARED_POINTS or not np.isfinite(side):
            out.append({"photos": [a + 1, b + 1], "blocks": 0})
            continue
        oa, ob = multi.objectives[a], multi.objectives[b]
        xa, xb = multi.layout.photo_vector(x_full, a), multi.layout.photo_vector(x_full, b)
        seen, u, v, ra, rb, ok = term.colour_residuals(xa, xb)
        shared = np.sum(ra * rb, 0)                         # |δ|² + noise with zero mean
        apart = 0.5 * np.sum((ra - rb) ** 2, 0)             # the noise
        # photo a's blocks (its own points and the pair's, in its pixels)
        ua, va, _, _ = oa.energy_and_gradient(xa, _residuals=True)
        cells = np.floor(np.concatenate([np.stack([ua, va], 1), np.stack([u, v], 1)]) / side).astype(np.int64)
        _, block = np.unique(cells, axis=0, return_inverse=True)
        block = block.ravel()
        own, pair = block[:oa.K], block[oa.K:]
        nb = int(block.max()) + 1
        count = np.bincount(pair[ok], minlength=nb)
        tau2 = np.bincount(pair[ok], shared[ok], minlength=nb) / np.maximum(count, 1)
        noise = np.bincount(pair[ok], apart[ok], minlength=nb) / np.maximum(count, 1)
        enough = count >= MIN_SHARED_POINTS
        if not enough.any():
            out.append({"photos": [a + 1, b + 1], "blocks": 0})
            continue
        sigma2 = float(np.median(noise[enough]))
        factor = np.where(enough, sigma2 / (sigma2 + np.maximum(tau2, 0.0)), 1.0)
        fa = factor[own]
        factors.setdefault(a, []).append(fa)
        # photo b: the nearest shared point's factor, within the shared points' own spacing
        S_pair = oa.s_mean[:, seen] + np.tensordot(xa[:term.ns], oa.s_basis[:, :, seen], 1)
        S_b = ob.s_mean + np.tensordot(xb[:ob.ns], ob.s_basis, 1)
        tree = cKDTree(S_pair.T)
        spacing = tree.query(S_pair.T, k=2)[0][:, 1]
        dist, nearest = tree.query(S_b.T)
        fb = np.where(dist <= 2.0 * np.percentile(spacing, 95), factor[pair][nearest], 1.0)
        factors.setdefault(b, []).append(fb)
        out.append({"photos": [a + 1, b + 1], "blocks": int(enough.sum()), "noise": sigma2,
                    "weight_mean": [float(fa.mean()), float(fb.mean())],
                    "weight_min": float(factor[enough].min()),
                    "share_of_points_below_half": [float(np.mean(fa < 0.5)), float(np.mean(fb < 0.5))]})
    for p, found in factors.items():
        obj = multi.objectives[p]
        obj.point_weights = (obj.point_weights * np.mean(found, 0)).astype(np.float32)
    return out
