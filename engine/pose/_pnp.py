"""Pose from 68 2D landmarks by solvePnP, the linear landmark shape fit, and the photo-only default camera."""


from __future__ import annotations

import numpy as np

from ..render import Camera

__all__ = ["estimate_pose", "fit_shape_to_landmarks", "landmark_rows", "default_camera", "reprojection_error"]


def _check(landmarks2d, model, image_size):
    lm = np.asarray(landmarks2d, dtype=np.float64)
    if lm.shape != (len(model.landmarks), 2) or not np.all(np.isfinite(lm)):
        raise ValueError(f"landmarks2d must be a finite ({len(model.landmarks)}, 2) array, got {lm.shape}")
    h, w = int(image_size[0]), int(image_size[1])
    if h <= 0 or w <= 0:
        raise ValueError(f"image_size must be (height, width) > 0, got {image_size}")
    return lm, h, w


def reprojection_error(camera: Camera, points3d: np.ndarray, landmarks2d: np.ndarray,
                       weights: np.ndarray | None = None) -> float:
    """RMS distance (px) between projected ``points3d`` and ``landmarks2d``."""
    d2 = np.sum((camera.project(points3d) - landmarks2d) ** 2, 1)
    if weights is None:
        return float(np.sqrt(np.mean(d2)))
    return float(np.sqrt(np.sum(weights * d2) / np.sum(weights)))


def _solve_pnp(points3d, landmarks2d, focal, cx, cy, w, h, guess: Camera | None = None) -> Camera:
    import cv2

    K = np.array([[focal, 0, cx], [0, focal, cy], [0, 0, 1.0]])
    obj = np.ascontiguousarray(points3d, np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(landmarks2d, np.float64).reshape(-1, 1, 2)
    if guess is not None:
        rvec, _ = cv2.Rodrigues(guess.R)
        tvec = guess.t.reshape(3, 1).copy()
        tvec[2] *= focal / guess.focal        # keep the projected size when the focal changes
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, rvec, tvec, useExtrinsicGuess=True,
                                      flags=cv2.SOLVEPNP_ITERATIVE)
    else:
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, flags=cv2.SOLVEPNP_SQPNP)
        if ok:
            ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, rvec, tvec, useExtrinsicGuess=True,
                                          flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise ValueError("could not estimate a pose from the landmarks (solvePnP failed); "
                         "check that they are 68 iBUG points in pixel coordinates")
    R, _ = cv2.Rodrigues(rvec)
    t = tvec.ravel()
    if t[2] <= 0:  # the mirrored solution behind the camera
        raise ValueError("pose estimate puts the face behind the camera; check the landmark order")
    return Camera(R, t, focal, cx, cy, w, h)


def _focal_search(make, w, h, focal_range=(0.6, 8.0), n_scan=12, n_golden=10):
    """Minimise ``make(f) -> (error, result)`` over focal lengths ``f = s·max(w, h)``.

    A focal at which ``make`` raises ``ValueError`` (no pose there: solvePnP failed, or its
    solution is the mirrored one behind the camera) counts as infinitely bad; only when every focal
    tried fails is the last of those errors raised.
    """
    failures: list[ValueError] = []
    given = make

    def make(f):
        try:
            return given(f)
        except ValueError as exc:
            failures.append(exc)
            return np.inf, None

    lo, hi = np.log(focal_range[0] * max(w, h)), np.log(focal_range[1] * max(w, h))
    grid = np.linspace(lo, hi, n_scan)
    results = [make(np.exp(g)) for g in grid]
    errs = np.array([r[0] for r in results])
    i = int(np.argmin(errs))
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, n_scan - 1)]
    best = results[i]
    gr = (np.sqrt(5) - 1) / 2
    c, d = b - gr * (b - a), a + gr * (b - a)
    rc, rd = make(np.exp(c)), make(np.exp(d))
    for _ in range(n_golden):
        if rc[0] < rd[0]:
            b, d, rd = d, c, rc
            c = b - gr * (b - a)
            rc = make(np.exp(c))
        else:
            a, c, rc = c, d, rd
            d = a + gr * (b - a)
            rd = make(np.exp(d))
    for r in (rc, rd):
        if r[0] < best[0]:
            best = r
    if best[1] is None and failures:
        raise failures[-1]
    return best


def estimate_pose(landmarks2d: np.ndarray, model, image_size, *, focal: float | None = None,
                  alpha: np.ndarray | None = None, weights: np.ndarray | None = None) -> Camera:
    """Perspective camera that projects the model's landmark vertices onto ``landmarks2d``.

    Parameters
    ----------
    landmarks2d : (68, 2) array
        0-based pixel coordinates (iBUG order).
    model : MorphableModel
    image_size : (height, width)
    focal : float, optional
        Focal length in px; searched (1-D, reprojection error) when None.
    alpha : array, optional
        Shape coefficients of the face whose landmarks are used (default: the mean).
    weights : (68,) array, optional
        Per-landmark weights for the focal search's error (solvePnP itself is unweighted; a
        landmark with weight 0 is left out).

    Returns
    -------
    Camera
        Principal point at the image centre (``(w − 1)/2, (h − 1)/2``).
    """
    lm, h, w = _check(landmarks2d, model, image_size)
    pts = model.landmark_positions(alpha).astype(np.float64)
    keep = np.ones(len(lm), bool) if weights is None else np.asarray(weights) > 0
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0

    def make(f):
        cam = _solve_pnp(pts[keep], lm[keep], f, cx, cy, w, h)
        return reprojection_error(cam, pts, lm, None if weights is None else weights), cam

    if focal is not None:
        return make(float(focal))[1]
    return _focal_search(make, w, h)[1]


def fit_shape_to_landmarks(landmarks2d: np.ndarray, model, camera: Camera, *, n_shape: int | None = None,
                           sigma_px: float = 2.0, weights: np.ndarray | None = None) -> np.ndarray:
    """Linear MAP estimate of ``α`` (σ units) from 2D landmarks for a fixed camera.

    Minimises ``Σ_l w_l ‖e_l(α)‖² / σ_px² + ‖α‖²`` where ``e_l`` is the perspective constraint
    ``(f·X_c − (u − c_x)·Z_c, f·Y_c − (v − c_y)·Z_c)`` divided by the current depth ``Z_c`` (≈ px).

    Parameters
    ----------
    sigma_px : float
        Assumed landmark error (px): smaller trusts the landmarks more than the prior.
    """
    k = model.n_shape if n_shape is None else min(int(n_shape), model.n_shape)
    ids = model.landmarks
    mean = model.shape_mean[ids].astype(np.float64)                                  # (68, 3)
    basis = (model.shape_basis[:k, ids, :] * model.shape_std[:k, None, None]).astype(np.float64)  # (k, 68, 3)
    return _linear_shape(landmarks2d, mean, basis, camera, sigma_px, weights)


def landmark_rows(landmarks2d, mean, bases, camera: Camera, weights=None) -> tuple[list, np.ndarray]:
    """The perspective constraints of 2D landmarks as linear rows: ``Σ_i A_i c_i + b ≈ 0``.

    For a fixed camera ``(f·X_c − (u − c_x)·Z_c, f·Y_c − (v − c_y)·Z_c) / Z_c`` (≈ px, ``Z_c`` at
    ``mean``) is linear in the coefficients ``c_i`` of each basis ``(k_i, 68, 3)`` added to ``mean``
    ``(68, 3)``; ``√weights`` is applied. Returns ``([A_i (136, k_i)], b (136,))``, u rows then v rows.
    """
    lm = np.asarray(landmarks2d, np.float64)
    R, t, f = camera.R, camera.t, camera.focal
    du = lm[:, 0] - camera.cx
    dv = lm[:, 1] - camera.cy
    z = (mean @ R[2] + t[2])                       # depth at the mean, for px-like units
    # rows a·X + b with X = mean + basis·α: a_u = f R0 − du R2
    a_u = f * R[0][None, :] - du[:, None] * R[2][None, :]          # (68, 3)
    a_v = f * R[1][None, :] - dv[:, None] * R[2][None, :]
    w = np.ones(len(lm)) if weights is None else np.asarray(weights, np.float64)
    sw = np.sqrt(np.maximum(w, 0.0)) / z
    A = [np.concatenate([np.einsum("lc,klc->lk", a_u, basis) * sw[:, None],
                         np.einsum("lc,klc->lk", a_v, basis) * sw[:, None]]) for basis in bases]
    b = np.concatenate([(np.sum(a_u * mean, 1) + f * t[0] - du * t[2]) * sw,
                        (np.sum(a_v * mean, 1) + f * t[1] - dv * t[2]) * sw])
    return A, b


def _linear_shape(landmarks2d, mean, basis, camera: Camera, sigma_px: float, weights) -> np.ndarray:
    """:func:`fit_shape_to_landmarks` given the landmark vertices' mean ``(68, 3)`` and scaled basis
    rows ``(k, 68, 3)`` (a caller that fits many times gathers them once)."""
    k = basis.shape[0]
    (A,), b = landmark_rows(landmarks2d, mean, [basis], camera, weights)
    lhs = A.T @ A / sigma_px ** 2 + np.eye(k)
    alpha = np.linalg.solve(lhs, -A.T @ b / sigma_px ** 2)
    return np.clip(alpha, -3.0, 3.0)


def default_camera(model, image_size, *, face_fraction: float = 0.45, focal_factor: float = 2.5) -> Camera:
    """A frontal camera with the model's mean face centred, about ``face_fraction`` of the image wide.

    Used when no landmarks are given (the paper's photo-only setting).
    """
    h, w = int(image_size[0]), int(image_size[1])
    mean = model.shape_mean.astype(np.float64)
    width_mm = np.ptp(mean[model.landmarks][:, 0]) if len(model.landmarks) else np.ptp(mean[:, 0])
    focal = focal_factor * max(w, h)
    R = np.diag([1.0, -1.0, -1.0])
    dist = focal * width_mm / (face_fraction * w)
    centre = mean[model.landmarks].mean(0)
    t = np.array([0.0, 0.0, dist]) - R @ centre
    return Camera(R, t, focal, (w - 1) / 2.0, (h - 1) / 2.0, w, h)
