"""One identity from several photos' landmarks: the joint start of a fit of several photos.

Each photo has its own MAP start (:func:`engine.pose._landmark_fit.fit_landmarks`: pose, focal and
its own shape). For their fixed cameras the perspective constraints are linear in the coefficients
(:func:`engine.pose.landmark_rows`); the photos' rows are stacked over the unknowns
``[α, e₁, …, e_n]`` (one identity, an expression per photo; ``[α, e]`` for photos of one moment),
each row weighted by its landmark's IRLS weight under that photo's noise model (a misplaced point
weighs little), with the N(0, 1) prior of every coefficient. Then each photo's pose is refined for the
new shape (robust Gauss–Newton, its own focal kept) and the jaw contour re-found, a few rounds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..render import Camera
from ._pnp import landmark_rows
from ._landmark_fit import _initial_pose, _own_q, _refine_pose, _rho_slope, _robust_cost

__all__ = ["PhotoLandmarks", "fit_landmarks_jointly"]


@dataclass
class PhotoLandmarks:
    """One photo's landmarks and their noise, and its own start (camera, landmark vertices)."""

    points: np.ndarray
    sigma: np.ndarray
    nu: float
    camera: Camera
    vertex_ids: np.ndarray
    contour: bool = False          # the jaw points follow the outline (2D convention)


def fit_landmarks_jointly(model, photos: list[PhotoLandmarks], n_identity: int, n_expression: int = 0,
                          start: np.ndarray | None = None, shared_expression: bool = False, rounds: int = 3,
                          contour=None):
    """The joint MAP identity (and expressions) of several photos' landmarks, their poses refined.

    Parameters
    ----------
    model
        The fit's view of the model (shape basis = identity then expression, σ units).
    photos : list of PhotoLandmarks
    n_identity, n_expression : int
    start : (n_identity,) array, optional
        The identity to refine poses for first (default the mean of nothing: zeros).
    shared_expression : bool
        One expression for every photo (taken at one moment).
    contour : engine.pose._contour.ContourRows, optional
        Jaw rows for the photos with ``contour``.

    Returns
    -------
    list of (camera, shape block [α, e_p], vertex_ids), one per photo.
    """
    k, ne, n = n_identity, n_expression, len(photos)
    id_basis = model.shape_basis[:k] * model.shape_std[:k, None, None]
    ex_basis = None if ne == 0 else model.shape_basis[k:k + ne] * model.shape_std[k:k + ne, None, None]
    alpha = np.zeros(k) if start is None else np.asarray(start, np.float64).copy()
    expr = [np.zeros(ne) for _ in range(n)]
    cams = [ph.camera for ph in photos]
    ids = [np.asarray(ph.vertex_ids, np.int64).copy() for ph in photos]
    inv_s2 = [np.where(np.isfinite(ph.sigma), 1.0 / np.maximum(ph.sigma, 1e-9) ** 2, 0.0) for ph in photos]
    width = k + ne * (1 if shared_expression else n)

    def positions(p, vids):
        pts = model.shape_mean[vids].astype(np.float64) + np.tensordot(alpha, id_basis[:, vids], 1)
        return pts + np.tensordot(expr[p], ex_basis[:, vids], 1) if ne else pts

    def expression_at(p):
        return k if shared_expression else k + p * ne

    for _ in range(rounds):
        rows, rhs = [], []
        for p, ph in enumerate(photos):
            q = _own_q(cams[p], positions(p, ids[p]), ph.points, inv_s2[p])
            weight = 2.0 * _rho_slope(q, ph.nu) * inv_s2[p]    # Σ w e² is twice the IRLS negative log-likelihood
            vids = ids[p]
            bases = [id_basis[:, vids]] + ([] if ne == 0 else [ex_basis[:, vids]])
            parts, b = landmark_rows(ph.points, model.shape_mean[vids].astype(np.float64), bases, cams[p], weight)
            A = np.zeros((len(b), width))
            A[:, :k] = parts[0]
            if ne:
                A[:, expression_at(p):expression_at(p) + ne] = parts[1]
            rows.append(A)
            rhs.append(b)
        A, b = np.concatenate(rows), np.concatenate(rhs)
        ok = np.all(np.isfinite(A), 1) & np.isfinite(b)       # a photo's degenerate rows are left out
        u = np.linalg.solve(A[ok].T @ A[ok] + np.eye(width), -A[ok].T @ b[ok])   # the prior ½|u|² → I
        u = np.clip(np.nan_to_num(u), -3.0, 3.0)
        alpha = u[:k]
        for p, ph in enumerate(photos):
            if ne:
                expr[p] = u[expression_at(p):expression_at(p) + ne]
            pts = positions(p, ids[p])
            if not math.isfinite(_cost(cams[p], pts, ph.points, inv_s2[p], ph.nu)):
                c = cams[p]   # the photo's own estimate failed: solvePnP again with the shared shape
                cams[p] = _initial_pose(pts, ph.points, c.focal, c.cx, c.cy, c.width, c.height, inv_s2[p] > 0)
            refined = _refine_pose(cams[p], pts, ph.points, inv_s2[p], ph.nu)
            # keep a refined pose only when it is finite and explains the landmarks better
            if _cost(refined, pts, ph.points, inv_s2[p], ph.nu) < _cost(cams[p], pts, ph.points, inv_s2[p], ph.nu):
                cams[p] = refined
            if contour is not None and ph.contour:
                ids[p][:17] = contour.select_from(positions(p, contour.vertices), cams[p])
    return [(cams[p], np.concatenate([alpha, expr[p]]) if ne else alpha.copy(), ids[p]) for p in range(n)]


def _cost(cam: Camera, pts, lm, inv_s2, nu) -> float:
    if not (np.all(np.isfinite(cam.R)) and np.all(np.isfinite(cam.t))):
        return math.inf
    if np.any(cam.to_camera(pts)[:, 2] <= 1e-3):
        return math.inf
    cost = _robust_cost(cam.R, cam.t, cam.focal, cam, pts, lm, inv_s2, nu)[0]
    return cost if math.isfinite(cost) else math.inf
