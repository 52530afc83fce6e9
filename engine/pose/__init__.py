"""Initial pose (and optionally shape) from 68 2D landmarks.

* :func:`estimate_pose` — perspective pose by ``cv2.solvePnP`` of the model's 68 landmark vertices
  (mean shape, or a given shape) against the 2D landmarks, with a 1-D search over the focal length
  when it is unknown (golden-section refinement of a log-spaced scan of the reprojection error).
* :func:`fit_shape_to_landmarks` — the linear landmark-only shape fit (like eos): for a fixed
  camera the perspective constraints ``f·X_c − (u − c_x)·Z_c = 0`` are linear in ``α``; solved with
  the Gaussian prior as Tikhonov term.
* :func:`estimate_pose_and_shape` — alternates the two (a few rounds), inside the focal search.
* :func:`default_camera` — the photo-only setting's start: a frontal face centred in the image.
"""

from __future__ import annotations

import numpy as np

from ..render import Camera

__all__ = ["estimate_pose", "fit_shape_to_landmarks", "estimate_pose_and_shape", "default_camera",
           "reprojection_error"]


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
                           sigma_px: float = 2.0, weights: np.ndarray | None = None, shift=None) -> np.ndarray:
    """Linear MAP estimate of ``α`` (σ units) from 2D landmarks for a fixed camera.

    Minimises ``Σ_l w_l ‖e_l(α)‖² / σ_px² + ‖α‖²`` where ``e_l`` is the perspective constraint
    ``(f·X_c − (u − c_x)·Z_c, f·Y_c − (v − c_y)·Z_c)`` divided by the current depth ``Z_c`` (≈ px).

    Parameters
    ----------
    sigma_px : float
        Assumed landmark error (px): smaller trusts the landmarks more than the prior.
    shift : engine.landmarks._noise.GroupShift, optional
        Correlated landmark groups: ``e_l`` is replaced by its own part (``weights`` weigh those)
        and the groups' profiled shifts enter with their prior (the equicorrelated likelihood).
    """
    k = model.n_shape if n_shape is None else min(int(n_shape), model.n_shape)
    ids = model.landmarks
    mean = model.shape_mean[ids].astype(np.float64)                                  # (68, 3)
    basis = (model.shape_basis[:k, ids, :] * model.shape_std[:k, None, None]).astype(np.float64)  # (k, 68, 3)
    return _linear_shape(landmarks2d, mean, basis, camera, sigma_px, weights, shift)


def _linear_shape(landmarks2d, mean, basis, camera: Camera, sigma_px: float, weights, shift) -> np.ndarray:
    """:func:`fit_shape_to_landmarks` given the landmark vertices' mean ``(68, 3)`` and scaled basis
    rows ``(k, 68, 3)`` (a caller that fits many times gathers them once)."""
    lm = np.asarray(landmarks2d, np.float64)
    k = basis.shape[0]
    R, t, f = camera.R, camera.t, camera.focal
    du = lm[:, 0] - camera.cx
    dv = lm[:, 1] - camera.cy
    z = (mean @ R[2] + t[2])                       # depth at the mean, for px-like units
    # rows a·X + b with X = mean + basis·α: a_u = f R0 − du R2
    a_u = f * R[0][None, :] - du[:, None] * R[2][None, :]          # (68, 3)
    a_v = f * R[1][None, :] - dv[:, None] * R[2][None, :]
    b_u = f * t[0] - du * t[2]
    b_v = f * t[1] - dv * t[2]
    w = np.ones(len(lm)) if weights is None else np.asarray(weights, np.float64)
    if shift is None:
        sw = np.sqrt(w) / z
        A = np.concatenate([np.einsum("lc,klc->lk", a_u, basis) * sw[:, None],
                            np.einsum("lc,klc->lk", a_v, basis) * sw[:, None]])
        b = np.concatenate([(np.sum(a_u * mean, 1) + b_u) * sw, (np.sum(a_v * mean, 1) + b_v) * sw])
    else:
        A, b = _shifted_rows(a_u, a_v, b_u, b_v, mean, basis, z, w, shift, sigma_px)
    lhs = A.T @ A / sigma_px ** 2 + np.eye(k)
    alpha = np.linalg.solve(lhs, -A.T @ b / sigma_px ** 2)
    return np.clip(alpha, -3.0, 3.0)


def _shifted_rows(a_u, a_v, b_u, b_v, mean, basis, z, w, shift, sigma_px):
    """The linear shape fit's rows under the equicorrelated landmark likelihood: each coordinate's
    residual rows split into the points' own parts and the groups' profiled shifts."""
    rows_u = np.c_[np.einsum("lc,klc->lk", a_u, basis), np.sum(a_u * mean, 1) + b_u] / z[:, None]   # [A | b], px
    rows_v = np.c_[np.einsum("lc,klc->lk", a_v, basis), np.sum(a_v * mean, 1) + b_v] / z[:, None]
    blocks = []
    for rows in (rows_u, rows_v):
        rows, shifts = shift.project_rows(rows)
        blocks.append(shifts * np.sqrt(shift.shift_prec)[:, None] * sigma_px)
        blocks.append(rows * np.sqrt(w)[:, None])
    Ab = np.concatenate(blocks)
    return Ab[:, :-1], Ab[:, -1]


def estimate_pose_and_shape(landmarks2d: np.ndarray, model, image_size, *, focal: float | None = None,
                            n_shape: int | None = None, sigma_px: float = 2.0, rounds: int = 4,
                            weights: np.ndarray | None = None) -> tuple[Camera, np.ndarray]:
    """Alternate :func:`estimate_pose` and :func:`fit_shape_to_landmarks` (inside the focal search).

    Returns the camera and ``α`` (length ``n_shape``).
    """
    lm, h, w = _check(landmarks2d, model, image_size)
    k = model.n_shape if n_shape is None else min(int(n_shape), model.n_shape)
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    keep = np.ones(len(lm), bool) if weights is None else np.asarray(weights) > 0

    def make(f, rounds=rounds):
        alpha = np.zeros(k)
        cam = None
        for _ in range(rounds):
            pts = model.landmark_positions(alpha).astype(np.float64)
            cam = _solve_pnp(pts[keep], lm[keep], f, cx, cy, w, h, guess=cam)
            alpha = fit_shape_to_landmarks(lm, model, cam, n_shape=k, sigma_px=sigma_px, weights=weights)
        pts = model.landmark_positions(alpha).astype(np.float64)
        cam = _solve_pnp(pts[keep], lm[keep], f, cx, cy, w, h, guess=cam)
        err = reprojection_error(cam, pts, lm, weights)
        # the MAP objective, so that the focal search does not trade prior for fit freely
        score = err ** 2 * len(lm) / sigma_px ** 2 + float(alpha @ alpha)
        return score, (cam, alpha)

    if focal is not None:
        return make(float(focal))[1]
    return _focal_search(make, w, h)[1]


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
