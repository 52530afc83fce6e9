"""The photo-only initial pose: a batched grid search over face position, distance and yaw."""

from __future__ import annotations

import numpy as np

from ._light import initial_light

__all__ = ["search_pose"]


def search_pose(obj, sigma: float, n_relit: int = 32) -> np.ndarray:
    """Find the face without landmarks: grid search over translation x/y/z and yaw with the mean face.

    Coarse grid 7 × 7 × 5 × 9 (yaw ±0.6 rad) with the default light, on the photo blurred by
    ``sigma`` (batched energy calls of ≤ 512 candidates); the ``n_relit`` best candidates are then
    re-ranked with their own visible sample points and least-squares light (with the default light
    a face shrunk inside the skin region can beat the true pose; with its light it cannot), and a
    fine grid 5 × 5 × 3 × 5 around the winner, with its light, gives the result (a full x).

    Parameters
    ----------
    obj : engine.objective.Objective
        An objective of the photo without a landmark term, posed at the default camera; its blur
        and sample points are changed (it is the search's own, not the fit's).
    sigma : float
        Blur (px) of the photo during the search.
    n_relit : int
        Coarse candidates re-ranked with their own sample points and light.

    Returns
    -------
    (D,) ndarray
        The best full parameter vector found (pose offsets in ``obj.layout``'s frame).
    """
    layout = obj.layout
    obj.set_blur(sigma)
    lo, hi = layout.lower, layout.upper
    idx = [layout.index(n) for n in ("trans_x", "trans_y", "trans_z", "rot_y")]

    def evaluate(base, axes):
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 4)
        X = np.broadcast_to(base, (len(grid), layout.size)).copy()
        X[:, idx] = grid
        energies = np.concatenate([obj.energy_full(X[i:i + 512]) for i in range(0, len(X), 512)])
        return X, energies

    coarse = [np.linspace(lo[idx[0]], hi[idx[0]], 7), np.linspace(lo[idx[1]], hi[idx[1]], 7),
              np.linspace(lo[idx[2]], hi[idx[2]], 5), np.linspace(-0.6, 0.6, 9)]
    X, energies = evaluate(layout.x_init, coarse)
    best, best_e = X[int(np.argmin(energies))], np.inf
    for i in np.argsort(energies)[:n_relit]:
        obj.resample(X[i], n_points=500)
        lit = initial_light(obj, X[i])
        e = float(obj.energy_full(lit[None])[0])
        if e < best_e:
            best, best_e = lit, e
    obj.resample(best, n_points=obj.n_points)
    fine = [best[i] + np.linspace(-1, 1, n) * (c[1] - c[0]) for i, n, c in zip(idx, (5, 5, 3, 5), coarse)]
    X, energies = evaluate(best, fine)
    return X[int(np.argmin(energies))]
