"""Several photos taken at one moment (a stereo pair, a multi-camera rig): one surface, compared with itself.

Every later photo is compared with the first through the shape (:class:`PhotoConsistency`: a surface
point both cameras see has one colour in both photos, up to a gain per channel), each comparison
weighted by its own noise scale; where the photos' colour residuals agree with each other — the colour
model wrong about the skin in the same way in every photo — the colour terms weigh less
(:func:`engine.fitting._robust.shared_albedo_weights`).
"""

from __future__ import annotations

import numpy as np

from ..objective import MultiPhotoObjective
from ..objective import BLOCK_LENGTHS, PhotoConsistency, block_scale
from ._robust import shared_albedo_weights

__all__ = ["add_consistency", "apply_shared_albedo", "measure_consistency", "CONSISTENCY_POINTS"]

#: Points of each comparison: as many as the coarse stage's photo term, at a quarter of its cost.
CONSISTENCY_POINTS = 500


def add_consistency(multi: MultiPhotoObjective, x_full: np.ndarray, noises, rngs) -> None:
    """Compare every later photo with the first (:class:`engine.objective._consistency.PhotoConsistency`):
    points of the first seen by both cameras at ``x_full``, each comparison weighted by its noise."""
    for p in range(1, multi.n_photos):
        term = PhotoConsistency(multi.objectives[0], multi.objectives[p], CONSISTENCY_POINTS,
                                rng=rngs[p].spawn(1)[0])
        multi.add_consistency(term, (0, p), None)
    multi.resample_consistency(x_full)
    measure_consistency(multi, x_full, noises)


def apply_shared_albedo(multi: MultiPhotoObjective, x_full: np.ndarray, noises) -> list[dict]:
    """Weigh down the colour terms where the photos of one moment share a residual the colour model
    cannot explain (:func:`engine.fitting._robust.shared_albedo_weights`); kept for the report. The
    photos' noise scales stay as measured on their own robust likelihoods: the weights say where the
    colour model is wrong, not that the rest of the photo is less noisy."""
    multi.shared_albedo = True
    found = shared_albedo_weights(multi, x_full, noises[0].length_px)
    multi.shared_albedo_report = found
    return found


def measure_consistency(multi: MultiPhotoObjective, x_full: np.ndarray, noises) -> list[dict]:
    """Each comparison's noise scale ``λ_ab`` at ``x_full`` from the information equality, as a photo's
    colour term's (blocks two of photo ``a``'s correlation lengths wide); stored in the objective and
    returned for the report. Too few points or blocks: the comparison is left out (weight 0)."""
    out = []
    for entry in multi.consistency:
        term, (a, b), _ = entry
        xa, xb = multi.layout.photo_vector(x_full, a), multi.layout.photo_vector(x_full, b)
        length = noises[a].length_px
        stats = {"lambda": None, "blocks": 0}
        if term.M and np.isfinite(length):
            u, v, r, valid, J = term.residuals_and_jacobian(xa, xb)
            stats = block_scale(u[valid], v[valid], r[:, valid], J[:, valid], term.M,
                                max(BLOCK_LENGTHS * length, 2.0))
        entry[2] = stats["lambda"]
        out.append({"photos": [a + 1, b + 1], "points": int(term.M), "lambda": stats["lambda"],
                    "blocks": int(stats["blocks"]), "energy": float(term.energy_full(xa[None], xb[None])[0])})
    multi.consistency_report = out
    return out
