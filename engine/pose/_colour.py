"""The initial colour: the colour coefficients' conditional MAP, alternated with the initial light.

The start used to compare the photo with the model's *mean* colour, so the residual the photo noise
is first measured on held the colour misfit as well as the photo's noise: the first stage then
weighed the photo as if it were several times noisier than it is, and had to find 99 colour
coefficients by search. The model's pixel is linear in the albedo ``T = T̄ + Σ βᵢ tᵢ`` (the
paper's eq. 3) under the Phong light, so given the shape, pose and light the energy (eq. 4) is
exactly quadratic in ``β`` and its minimum under the N(0, 1) prior is one Newton step. The light's
least squares (:func:`engine.pose._light.initial_light`, fitted with the mean colour) depends on the
colour and the colour's MAP on the light, so the light is fitted again to the solved colour and the
colour to that light (``rounds`` times; the first solve takes most of what the alternation gains).
"""

from __future__ import annotations

import numpy as np

from ._light import initial_light

__all__ = ["colour_map", "initial_colour"]


def _newton(x: np.ndarray, sl: slice, curvature: np.ndarray, prior: np.ndarray, gradient: np.ndarray,
            lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """``x`` with ``x[sl]`` moved to the quadratic's minimum, within the bounds."""
    H = curvature + np.diag(2.0 * np.broadcast_to(prior, (curvature.shape[0],)))
    out = np.array(x, np.float64)
    try:
        step = np.linalg.solve(H, gradient[sl])
    except np.linalg.LinAlgError:        # no colour evidence and no prior: keep the colour
        return out
    out[sl] = np.clip(out[sl] - step, lower[sl], upper[sl])
    return out


def colour_map(multi, x: np.ndarray) -> np.ndarray:
    """``x`` with the shared colour coefficients at their MAP given everything else (one exact Newton step).

    Parameters
    ----------
    multi : engine.objective.MultiPhotoObjective
        The fit's objective over every photo: each photo's curvature at its own vector, weighted by its
        energy factor, and the shared prior once (in the photo noise's unit).
    x : (D,) ndarray
        Combined full parameter vector.

    Returns
    -------
    (D,) ndarray
    """
    lay = multi.layout
    ns, nc = lay.n_shape, lay.n_colour
    if nc == 0:
        return np.array(x, np.float64)
    H = sum(c * obj.colour_curvature(lay.photo_vector(x, p))
            for p, (c, obj) in enumerate(zip(multi.photo_weights, multi.objectives)))
    _, g = multi.energy_and_gradient(x)
    return _newton(x, slice(ns, ns + nc), H, multi.colour_prior, g, lay.lower, lay.upper)


def initial_colour(multi, x: np.ndarray, rounds: int = 1) -> np.ndarray:
    """The shared colour's MAP at ``x``, then ``rounds`` times each photo's light least squares for that
    colour and the colour's MAP for those lights (one round takes most of what the alternation gains)."""
    lay = multi.layout
    x = colour_map(multi, x)
    for _ in range(int(rounds)):
        x = np.array(x, np.float64)
        for p, obj in enumerate(multi.objectives):
            x[lay.photo_index[p]] = obj.layout.clip(initial_light(obj, lay.photo_vector(x, p)))
        x = colour_map(multi, x)
    return x
