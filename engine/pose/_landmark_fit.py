"""The initial estimate from 2D landmarks as a MAP problem: pose, focal length and shape.

Minimises, over the camera (rotation, translation, focal ``f``) and the shape ``α`` (σ units)::

    F = Σ_j ρ(|π(X_j(α)) − l_j|² / σ_j²) + ½ |α|² + ½ ((log f − μ_f) / s_f)²

* ``ρ`` is the landmark noise model's negative log-likelihood (:mod:`engine.landmarks._noise`:
  Student-t ``(ν+2)/2 · log(1 + q/ν)``, or ``q/2`` for a Gaussian), so the balance of landmarks
  and prior follows from the measured noise ``σ_j`` instead of a hand-set weight;
* the focal prior is a log-normal over real cameras (or none when the focal is known: EXIF or
  given, :func:`focal_prior`);
* for 2D-convention landmarks the 17 jaw points are tied to the model's occluding contour at the
  current pose (:mod:`engine.pose._contour`), re-found every round.

Per focal length it alternates a robust Gauss–Newton pose step (IRLS weights from ``ρ``), the
linear MAP shape fit of :func:`engine.pose.fit_shape_to_landmarks` with the same weights, and the
contour; the focal is a 1-D search of ``F`` (log-spaced scan + golden section), as before but on
the MAP objective, so the prior, not the landmarks' weak perspective cue, decides when they
cannot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..render import Camera
from ._pnp import _focal_search, _linear_shape, _solve_pnp
from ._refine_kernel import refine_pose

__all__ = ["LandmarkFit", "fit_landmarks", "focal_prior", "FOCAL_PRIOR_MM", "FOCAL_PRIOR_LOG_SD"]

#: Log-normal prior over the full-frame-equivalent focal lengths of real cameras: median 50 mm;
#: ±2 s.d. spans 18–136 mm (phone main cameras 24–28 mm, portrait lenses 50–135 mm).
FOCAL_PRIOR_MM = 50.0
FOCAL_PRIOR_LOG_SD = 0.5
_FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)


def focal_prior(image_size, median_mm: float = FOCAL_PRIOR_MM,
                log_sd: float = FOCAL_PRIOR_LOG_SD) -> tuple[float, float]:
    """``(μ, s)`` of the prior on ``log f`` (f in px) for an image of ``(height, width)``."""
    diag = math.hypot(float(image_size[0]), float(image_size[1]))
    return math.log(median_mm * diag / _FULL_FRAME_DIAGONAL_MM), float(log_sd)


@dataclass
class LandmarkFit:
    """The landmark step's estimate.

    Attributes
    ----------
    camera : Camera
    alpha : (n_shape,) ndarray
    vertex_ids : (68,) int ndarray
        The model vertex of each landmark (the jaw's follow the contour for 2D landmarks).
    cost : float
        ``F`` at the estimate.
    weights : (68,) ndarray
        The final IRLS weight of each landmark relative to a Gaussian (1 = fully trusted).
    """

    camera: Camera
    alpha: np.ndarray
    vertex_ids: np.ndarray
    cost: float
    weights: np.ndarray


def _rho(q, nu):
    return 0.5 * (nu + 2.0) * np.log1p(q / nu) if nu else 0.5 * q


def _rho_slope(q, nu):
    """``dρ/dq``."""
    return 0.5 * (nu + 2.0) / (nu + q) if nu else np.full_like(q, 0.5)


def _skew(v):
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], -1), np.stack([v[:, 2], z, -v[:, 0]], -1),
                     np.stack([-v[:, 1], v[:, 0], z], -1)], 1)


def _robust_cost(R, t, f, cam, pts, lm, inv_s2, nu):
    """``F``'s landmark part, with the residuals ``r``, ``q = |r|²/σ²`` and the camera-space points."""
    Xc = pts @ R.T + t
    z = Xc[:, 2]
    if not np.all(np.isfinite(Xc)) or np.any(z <= 1e-3):
        return np.inf, None, None, None, None
    r = np.stack([f * Xc[:, 0] / z + cam.cx, f * Xc[:, 1] / z + cam.cy], 1) - lm
    q = np.sum(r * r, 1) * inv_s2
    return float(np.sum(_rho(q, nu))), r, q, Xc


def _own_q(cam, pts, lm, inv_s2):
    """``|r_i|² / σ_i²`` of each landmark's residual at ``cam``."""
    r = cam.project(pts) - lm
    return np.sum(r ** 2, 1) * inv_s2


def _refine_pose(cam: Camera, pts: np.ndarray, lm: np.ndarray, inv_s2: np.ndarray, nu: float,
                 iterations: int = 8) -> Camera:
    """Robust Levenberg–Marquardt on rotation (left-multiplied increments) and translation, fixed
    focal; a step is taken only when it lowers the robust cost (compiled:
    :mod:`engine.pose._refine_kernel`; this loop is its reference, and the fallback without numba)."""
    done = refine_pose(cam.R, cam.t, cam.focal, cam.cx, cam.cy, pts, lm, inv_s2, nu, iterations)
    if done is not None:
        return Camera(done[0], done[1], cam.focal, cam.cx, cam.cy, cam.width, cam.height)
    return _refine_pose_numpy(cam, pts, lm, inv_s2, nu, iterations)


def _refine_pose_numpy(cam: Camera, pts, lm, inv_s2, nu, iterations: int = 8) -> Camera:
    """:func:`_refine_pose` in numpy (the compiled kernel's reference)."""
    R, t, f = cam.R.copy(), cam.t.copy(), cam.focal
    cost, r, q, Xc = _robust_cost(R, t, f, cam, pts, lm, inv_s2, nu)
    damping = 1e-6
    for _ in range(iterations):
        if r is None:
            break
        z = Xc[:, 2]
        w = 2.0 * _rho_slope(q, nu) * inv_s2                      # IRLS weight per landmark
        Jp = np.zeros((len(pts), 2, 3))
        Jp[:, 0, 0] = f / z
        Jp[:, 0, 2] = -f * Xc[:, 0] / z ** 2
        Jp[:, 1, 1] = f / z
        Jp[:, 1, 2] = -f * Xc[:, 1] / z ** 2
        J = np.concatenate([-Jp @ _skew(pts @ R.T), Jp], 2)      # (n, 2, 6): d r / d(ω, δt)
        H = np.einsum("n,nai,naj->ij", w, J, J)
        g = np.einsum("n,nai,na->i", w, J, r)
        for _ in range(8):
            step = -np.linalg.solve(H + damping * (np.trace(H) / 6 + 1e-12) * np.eye(6), g)
            if not np.all(np.isfinite(step)):
                damping *= 10
                continue
            dR, _ = cv2.Rodrigues(step[:3])
            R_new, t_new = dR @ R, t + step[3:]
            new = _robust_cost(R_new, t_new, f, cam, pts, lm, inv_s2, nu)
            if new[0] <= cost:
                R, t, (cost, r, q, Xc) = R_new, t_new, new
                damping = max(damping / 10, 1e-9)
                break
            damping *= 10
        else:
            break
        if np.linalg.norm(step) < 1e-7:
            break
    return Camera(R, t, f, cam.cx, cam.cy, cam.width, cam.height)


def _initial_pose(pts, lm, f, cx, cy, w, h, keep) -> Camera:
    """A start for the robust steps: solvePnP of the landmarks that count (:func:`engine.pose._solve_pnp`)."""
    return _solve_pnp(pts[keep], lm[keep], f, cx, cy, w, h)


def fit_landmarks(landmarks2d: np.ndarray, model, image_size, *, sigma_px: np.ndarray, nu: float | None,
                  contour=None, focal: float | None = None, prior: tuple[float, float] | None = None,
                  n_shape: int | None = None, rounds: int = 4, shape: bool = True) -> LandmarkFit:
    """MAP pose, focal and shape from 2D landmarks (see the module docstring).

    Parameters
    ----------
    landmarks2d : (68, 2) array
        0-based pixels.
    model : MorphableModel
    image_size : (height, width)
    sigma_px : (68,) array
        Noise scale of each landmark (px); ``inf`` leaves a landmark out.
    nu : float or None
        Student-t degrees of freedom (None: Gaussian).
    contour : engine.pose._contour.ContourRows, optional
        Jaw rows for 2D-convention landmarks (None: fixed landmark vertices, the 3D convention).
    focal : float, optional
        Known focal length (px); else searched under ``prior``.
    prior : (μ, s), optional
        Log-normal focal prior (:func:`focal_prior`); None: no prior (a free search).
    n_shape : int, optional
        Shape components used (default all); ``shape=False`` keeps ``α = 0``.
    """
    lm = np.asarray(landmarks2d, np.float64)
    h, w = int(image_size[0]), int(image_size[1])
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    sig = np.asarray(sigma_px, np.float64)
    inv_s2 = np.where(np.isfinite(sig), 1.0 / np.maximum(sig, 1e-9) ** 2, 0.0)
    keep = inv_s2 > 0
    nu = float(nu) if nu else 0.0
    k = model.n_shape if n_shape is None else min(int(n_shape), model.n_shape)
    # only the landmark vertices and the contour candidates are ever needed: their rows, once
    pool = np.unique(np.concatenate([np.asarray(model.landmarks), [] if contour is None else contour.vertices]))
    pool = pool.astype(np.int64)
    pool_mean = model.shape_mean[pool].astype(np.float64)
    pool_basis = (model.shape_basis[:k, pool] * model.shape_std[:k, None, None]).astype(np.float64)

    def positions(alpha, ids):
        at = np.searchsorted(pool, ids)
        return pool_mean[at] + np.tensordot(alpha, pool_basis[:, at], 1)

    if contour is not None:          # the candidates' rows in their order, flat: one GEMV per round
        at = np.searchsorted(pool, contour.vertices)
        cand_mean = pool_mean[at]
        cand_flat = np.ascontiguousarray(pool_basis[:, at].reshape(k, 3 * len(at)))   # k may be 0

    def candidates(alpha):
        if not alpha.any():          # each focal's first round: the mean, without the large GEMV
            return cand_mean
        return cand_mean + (alpha @ cand_flat).reshape(-1, 3)

    def at_focal(f):
        alpha, ids = np.zeros(k), np.asarray(model.landmarks, np.int64).copy()
        cam = _initial_pose(positions(alpha, ids), lm, f, cx, cy, w, h, keep)
        for _ in range(rounds):
            cam = _refine_pose(cam, positions(alpha, ids), lm, inv_s2, nu)
            if contour is not None:
                ids[:17] = contour.select_from(candidates(alpha), cam)
            if shape and k:
                q = _own_q(cam, positions(alpha, ids), lm, inv_s2)
                weights = 2.0 * _rho_slope(q, nu) * inv_s2      # Σ w e² + |α|² is 2 × the IRLS MAP
                at = np.searchsorted(pool, ids)
                new = _linear_shape(lm, pool_mean[at], pool_basis[:, at], cam, 1.0, weights)
                if not np.all(np.isfinite(new)):
                    break
                alpha = new
        cam = _refine_pose(cam, positions(alpha, ids), lm, inv_s2, nu)
        q = _own_q(cam, positions(alpha, ids), lm, inv_s2)
        cost = float(np.sum(_rho(q, nu)) + 0.5 * alpha @ alpha)
        if not np.isfinite(cost):        # a focal so short that the face would sit behind the lens
            return np.inf, LandmarkFit(cam, np.zeros(k), ids, np.inf, np.zeros(len(lm)))
        if prior is not None:
            cost += 0.5 * ((math.log(f) - prior[0]) / prior[1]) ** 2
        rel = np.where(keep, _rho_slope(q, nu) / (_rho_slope(np.zeros(1), nu)[0]), 0.0)
        return cost, LandmarkFit(cam, alpha, ids, cost, rel)

    if focal is not None:
        return at_focal(float(focal))[1]
    if prior is not None:
        # search ±3 s.d. of the prior: beyond it the prior alone outweighs any landmark evidence
        lo, hi = math.exp(prior[0] - 3 * prior[1]), math.exp(prior[0] + 3 * prior[1])
        rng = (lo / max(w, h), hi / max(w, h))
    else:
        rng = (0.6, 8.0)
    return _focal_search(at_focal, w, h, focal_range=rng)[1]

