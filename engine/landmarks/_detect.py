"""Automatic face detection and 68-point iBUG landmarks, offline, with dlib.

Models (all installed by pip, nothing is downloaded at run time):

* face detector: dlib's HOG + linear SVM frontal face detector, built into the ``dlib-bin``
  wheel (Boost Software License); when it finds nothing, dlib's CNN "MMOD" face detector
  (``mmod_human_face_detector.dat``) as a slower fallback that also finds turned faces;
* landmarks: dlib's ensemble-of-regression-trees shape predictor
  ``shape_predictor_68_face_landmarks.dat`` (Kazemi & Sullivan 2014), shipped with the MMOD
  file by the ``face-recognition-models`` package (package licence MIT). **The 68-point model
  was trained by dlib's author on the iBUG 300-W data set, whose terms exclude commercial
  use**; dlib's author says to ask about licensing before using it commercially. A commercial
  deployment must pass its own landmarks or replace this model.

A detector (and a 2D annotator) puts the jaw points of a turned face on its silhouette; the
AFLW2000-3D convention of facefit's benchmark photos puts the far-side jaw points where the
3D jaw projects, on the cheek. The jaw points of a detector are therefore a biased target for
a 3D fit of a turned face (see docs/landmarks.md).
"""

from __future__ import annotations

import importlib.util
import threading
from functools import lru_cache
from pathlib import Path

import numpy as np

#: Detection runs on a copy whose longest side is at most this (faces in bigger photos are big
#: enough to be found at this size; the landmarks are then placed on the full-size image).
DETECTION_MAX_SIDE = 800
#: Images whose detection copy is at most this long are also searched upsampled ×2 when the
#: first pass finds nothing (finds faces down to ~40 px wide; costs 4× the first pass).
UPSAMPLE_MAX_SIDE = 800
#: The CNN fallback runs on a copy at most this long (about 1 s on one core for 512 px).
CNN_MAX_SIDE = 512

#: Downward shift of a CNN box, in box widths, to match the HOG boxes' framing.
CNN_BOX_SHIFT = 0.1

_lock = threading.Lock()


class NoFaceError(ValueError):
    """No face was found in the photo (the message says what to do instead)."""


def _models_dir() -> Path:
    # Locate the package's files without importing it: its __init__ imports pkg_resources,
    # which recent setuptools no longer ships.
    spec = importlib.util.find_spec("face_recognition_models")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("automatic landmark detection needs the 'face-recognition-models' package "
                           "(pip install face-recognition-models), or pass the 68 landmarks yourself")
    return Path(list(spec.submodule_search_locations)[0]) / "models"


def _dlib():
    try:
        import dlib
    except ImportError:
        raise RuntimeError("automatic landmark detection needs dlib (pip install dlib-bin), "
                           "or pass the 68 landmarks yourself") from None
    return dlib


@lru_cache(maxsize=1)
def _hog_detector():
    return _dlib().get_frontal_face_detector()


@lru_cache(maxsize=1)
def _shape_predictor():
    path = _models_dir() / "shape_predictor_68_face_landmarks.dat"
    if not path.exists():
        raise RuntimeError(f"the landmark model {path} is missing; reinstall face-recognition-models")
    return _dlib().shape_predictor(str(path))


@lru_cache(maxsize=1)
def _cnn_detector():
    path = _models_dir() / "mmod_human_face_detector.dat"
    if not path.exists():
        raise RuntimeError(f"the face detector model {path} is missing; reinstall face-recognition-models")
    return _dlib().cnn_face_detection_model_v1(str(path))


def preload_models(cnn: bool = False) -> None:
    """Load the detector and the 68-point model now (≈ 0.9 s) instead of at the first detection.

    A process that forks workers (RQ forks a work horse per job) calls this once before forking,
    so every job finds the models in memory.
    """
    _hog_detector()
    _shape_predictor()
    if cnn:
        _cnn_detector()


def _resized(image: np.ndarray, max_side: int) -> tuple[np.ndarray, float]:
    """A copy scaled so its longest side is at most ``max_side``, and the scale used."""
    import cv2

    longest = max(image.shape[:2])
    if longest <= max_side:
        return np.ascontiguousarray(image), 1.0
    scale = max_side / longest
    size = (max(1, round(image.shape[1] * scale)), max(1, round(image.shape[0] * scale)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA), scale


def detect_faces(image: np.ndarray, *, cnn_fallback: bool = True) -> list[dict]:
    """Find faces: a list of ``{"box": (left, top, right, bottom), "score", "detector"}``.

    Boxes are in the pixel coordinates of ``image``, largest first. The HOG detector runs
    first (tens of ms); the CNN detector only when HOG finds nothing.
    """
    small, scale = _resized(image, DETECTION_MAX_SIDE)
    faces = []
    with _lock:  # dlib's detectors are not documented as thread-safe
        detector = _hog_detector()
        passes = [0, 1] if max(small.shape[:2]) <= UPSAMPLE_MAX_SIDE else [0]
        for upsample in passes:
            rects, scores, _ = detector.run(small, upsample, 0.0)
            if len(rects):
                faces = [{"box": _scale_box(r, scale), "score": float(s), "detector": "hog"}
                         for r, s in zip(rects, scores)]
                break
        if not faces and cnn_fallback:
            tiny, tiny_scale = _resized(image, CNN_MAX_SIDE)
            for d in _cnn_detector()(tiny, 0):
                left, top, right, bottom = _scale_box(d.rect, tiny_scale)
                # MMOD boxes sit about 0.1 box widths higher than the HOG boxes the shape predictor
                # was trained with (measured on 9 frontal photos where both detect): shift them.
                shift = CNN_BOX_SHIFT * (right - left)
                faces.append({"box": (left, top + shift, right, bottom + shift), "score": float(d.confidence),
                              "detector": "cnn"})
    faces.sort(key=lambda f: -(f["box"][2] - f["box"][0]) * (f["box"][3] - f["box"][1]))
    return faces


def _scale_box(rect, scale: float) -> tuple[float, float, float, float]:
    return (rect.left() / scale, rect.top() / scale, rect.right() / scale, rect.bottom() / scale)


def detect_landmarks(image: np.ndarray, *, cnn_fallback: bool = True) -> np.ndarray:
    """Detect the largest face in an RGB photo and its 68 iBUG landmarks.

    Parameters
    ----------
    image : (H, W, 3) uint8 RGB
    cnn_fallback : bool
        When the fast HOG detector finds no face, try dlib's CNN detector (about 1 s more).

    Returns
    -------
    numpy.ndarray
        ``(68, 2)`` float64, 0-based pixel coordinates, iBUG order.

    Raises
    ------
    NoFaceError
        No face found.
    ValueError
        ``image`` is not an ``(H, W, 3)`` uint8 array.
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"detect_landmarks needs an (H, W, 3) uint8 RGB image, got {image.shape} {image.dtype}")
    dlib = _dlib()
    faces = detect_faces(image, cnn_fallback=cnn_fallback)
    if not faces:
        raise NoFaceError(f"no face found in the {image.shape[1]}x{image.shape[0]} photo; use a photo where the "
                          "face is clearly visible (at least ~60 pixels wide, not in profile), or pass the 68 "
                          "landmarks yourself (.pts or JSON)")
    left, top, right, bottom = faces[0]["box"]
    rect = dlib.rectangle(int(round(left)), int(round(top)), int(round(right)), int(round(bottom)))
    image = np.ascontiguousarray(image)
    with _lock:
        shape = _shape_predictor()(image, rect)
    points = np.array([[shape.part(i).x, shape.part(i).y] for i in range(68)], dtype=np.float64)
    # The predictor may put points of a face at the border slightly outside the picture.
    points[:, 0] = np.clip(points[:, 0], 0, image.shape[1] - 1)
    points[:, 1] = np.clip(points[:, 1], 0, image.shape[0] - 1)
    return points
