"""Step 1 of a fit, per photo: the 2D landmarks (given, detected or none) and their noise model."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import landmarks as detector      # looked up at call time: a test or a service may swap it
from ..landmarks import LandmarkNoise, NoFaceError, validate_landmarks
from ._options import FitError, FitOptions

__all__ = ["Landmarks2D", "find_landmarks", "landmark_entries", "check_landmark_order", "faces_warning"]


@dataclass
class Landmarks2D:
    """One photo's landmarks and how much the landmark term trusts each.

    Attributes
    ----------
    points : (68, 2) ndarray or None
        0-based pixel positions; None for a photo-only fit.
    source : {"given", "detected"} or None
    sigma : (68,) ndarray or None
        Noise scale of each landmark (px) from the measured noise model (:mod:`engine.landmarks._noise`).
    nu : float or None
        Student-t degrees of freedom of that noise.
    convention : {"2d", "3d"} or None
        Whether the jaw points follow the outline in the photo (2d) or fixed 3D points (3d).
    faces : dict or None
        Detected landmarks: the faces found, ``{"count", "box_used", "boxes", "scores", "detector"}``
        (:class:`engine.landmarks.FaceDetection`; boxes ``(left, top, right, bottom)`` px, largest first);
        None for given landmarks or none.
    """

    points: np.ndarray | None
    source: str | None
    sigma: np.ndarray | None = None
    nu: float | None = None
    convention: str | None = None
    faces: dict | None = None


def landmark_entries(landmarks, n: int) -> list:
    """One landmark entry per photo from ``fit``'s ``landmarks`` argument."""
    if landmarks is None or isinstance(landmarks, str):
        return [landmarks] * n
    if isinstance(landmarks, np.ndarray) and landmarks.ndim == 2 and n == 1:
        return [landmarks]
    if isinstance(landmarks, np.ndarray) and landmarks.ndim == 3:
        landmarks = list(landmarks)
    if not isinstance(landmarks, (list, tuple)):
        raise FitError("landmarks must be 'detect', None, a (68, 2) array for one photo, or a list with one "
                       "entry per photo (a (68, 2) array, 'detect' or None)")
    if n == 1 and len(landmarks) == 68 and np.ndim(landmarks[0]) == 1:
        return [np.asarray(landmarks, np.float64)]         # one photo's points as a nested list
    if len(landmarks) != n:
        raise FitError(f"{len(landmarks)} landmark entries for {n} photos: give one per photo, in the photos' "
                       "order (None for a photo without landmarks, 'detect' to detect them)")
    return list(landmarks)


def check_landmark_order(points: np.ndarray, name: str) -> None:
    """Refuse landmarks that are not in iBUG order: the subject's right eye (37–42) must be on the
    image's left of the left eye (43–48) as seen from the brows above the mouth — a mirrored or
    other-convention file, or the landmarks of another photo, fails this or the pose."""
    lm = np.asarray(points, np.float64)
    right = lm[45] - lm[36]                                  # outer eye corners, across the face
    up = lm[17:27].mean(0) - lm[48:68].mean(0)               # mouth → brows
    cross = right[0] * up[1] - right[1] * up[0]
    if not (cross < 0):
        raise FitError(f"{name}: the landmarks are not in iBUG 68 order (left and right are swapped, or the "
                       "face is upside down): landmark 37 must be the outer corner of the eye on the image's left")


def find_landmarks(landmarks, photo: np.ndarray, opts: FitOptions, name: str = "photo 1") -> Landmarks2D:
    """Given landmarks validated, ``"detect"`` detected, None (photo only) passed on; errors name the photo."""
    if landmarks is None:
        return Landmarks2D(None, None)
    if isinstance(landmarks, str):
        if landmarks != "detect":
            raise FitError(f"{name}: landmarks must be a (68, 2) array, 'detect' or None, got {landmarks!r}")
        try:
            found = detector.detect_face(photo)
        except NoFaceError as exc:
            raise NoFaceError(f"{name}: {exc}") from None
        points, source, faces = np.asarray(found.points, np.float64), "detected", faces_found(found)
    else:
        try:
            points, source = np.asarray(validate_landmarks(landmarks, photo.shape), np.float64), "given"
        except ValueError as exc:
            raise FitError(f"{name}: {exc}") from None
        faces = None
    check_landmark_order(points, name)
    noise = LandmarkNoise.detected() if source == "detected" else LandmarkNoise.given()
    convention = opts.landmark_convention or ("2d" if source == "detected" else "3d")
    return Landmarks2D(points, source, noise.sigma_px(points), noise.nu, convention, faces)


def faces_found(found) -> dict:
    """The faces of a :class:`engine.landmarks.FaceDetection` as :attr:`Landmarks2D.faces` holds them."""
    boxes = np.asarray(found.boxes, np.float64).reshape(-1, 4)
    return {"count": int(len(boxes)), "box_used": boxes[0].copy(), "boxes": boxes,
            "scores": np.asarray(found.scores, np.float64), "detector": str(found.detector)}


def faces_warning(index: int, name: str, faces: dict | None) -> str | None:
    """The warning for a photo where the detector found several faces (None for one, or no detection):
    which photo, how many faces, and the box of the one fitted (the largest), in the photo's pixels."""
    if not faces or faces["count"] < 2:
        return None
    label = f"photo {index + 1}" if name == f"photo {index + 1}" else f"photo {index + 1} ({name})"
    box = ", ".join(str(int(round(v))) for v in faces["box_used"])
    return (f"{label}: {faces['count']} faces found; fitted the largest, box [{box}] px (to fit another, crop the "
            "photo to it or give its landmarks)")
