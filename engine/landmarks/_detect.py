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

import atexit
import hashlib
import importlib.util
import json
import os
import subprocess
import sys
import threading
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

#: What detects the landmarks and under which terms (reported by ``report.json`` and ``GET /v1/info``).
DETECTOR = {"name": "dlib", "face_detector": "HOG + linear SVM, CNN (MMOD) fallback",
            "landmarks": "shape_predictor_68_face_landmarks (Kazemi & Sullivan 2014), 68 iBUG points",
            "licence": "dlib: Boost Software License; the 68-point model was trained on iBUG 300-W, whose terms "
                       "exclude commercial use: a commercial deployment must pass its own landmarks"}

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


@dataclass(frozen=True, eq=False)
class FaceDetection:
    """The faces found in a photo and the 68 landmarks of the largest (:func:`detect_face`).

    Attributes
    ----------
    points : (68, 2) float64 ndarray
        The largest face's landmarks, 0-based pixels, iBUG order.
    boxes : (n, 4) float64 ndarray
        ``(left, top, right, bottom)`` of every face counted, in the pixels of the image given, largest
        first; ``boxes[0]`` is the face the landmarks are of. Only the detector's own detections count
        (its score threshold), and not one around a landmark of the largest face (part of that face).
    scores : (n,) float64 ndarray
        The detector's score of each box.
    detector : {"hog", "cnn"}
        Which of dlib's detectors found them (the CNN one only runs when HOG finds nothing).
    """

    points: np.ndarray
    boxes: np.ndarray
    scores: np.ndarray
    detector: str

    @property
    def count(self) -> int:
        """How many faces were found (at least 1)."""
        return len(self.boxes)

    @property
    def box(self) -> np.ndarray:
        """The box of the face the landmarks are of (the largest)."""
        return self.boxes[0]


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
    """dlib's frontal face detector, read from its saved copy when there is one.

    ``get_frontal_face_detector()`` decompresses the detector from a string built into dlib
    (≈ 0.3 s of CPU); dlib's own ``save`` writes the same detector uncompressed and
    ``fhog_object_detector(path)`` reads it back in about a millisecond, so the first process
    saves it (:func:`_detector_cache_path`) and later ones read it.
    """
    dlib = _dlib()
    path = _detector_cache_path(dlib)
    if path is not None and path.is_file():
        try:
            return dlib.fhog_object_detector(str(path))
        except Exception:  # a damaged or foreign file: rebuilt and saved again below
            pass
    detector = dlib.get_frontal_face_detector()
    if path is not None:
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            detector.save(str(tmp))
            os.replace(tmp, path)   # a reader never sees half a file
        except Exception:  # read-only install: built each time, as before
            tmp.unlink(missing_ok=True)
    return detector


def _detector_cache_path(dlib) -> Path | None:
    """Where the saved detector lives: ``$FACEFIT_CACHE_DIR``, else this package's ``__pycache__``
    when it is writable (as numba's kernel cache, ``engine/objective/_kernel.py``); None: no copy."""
    name = f"frontal_face_detector-dlib{getattr(dlib, '__version__', 'unknown')}.svm"
    folder = os.environ.get("FACEFIT_CACHE_DIR")
    if folder:
        return Path(folder) / name
    here = Path(__file__).resolve().parent
    cache = here / "__pycache__"
    if os.access(cache if cache.is_dir() else here, os.W_OK):
        return cache / name
    return None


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

    Boxes are in the pixel coordinates of ``image``, largest first: every detection at the
    detector's own threshold (:func:`detect_face` counts the faces). The HOG detector runs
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
        ``(68, 2)`` float64, 0-based pixel coordinates, iBUG order (:attr:`FaceDetection.points` of
        :func:`detect_face`, which also says how many faces were found).

    Raises
    ------
    NoFaceError
        No face found.
    ValueError
        ``image`` is not an ``(H, W, 3)`` uint8 array.
    """
    return detect_face(image, cnn_fallback=cnn_fallback).points


def detect_face(image: np.ndarray, *, cnn_fallback: bool = True) -> FaceDetection:
    """Detect the faces in an RGB photo and the 68 iBUG landmarks of the largest.

    Parameters
    ----------
    image : (H, W, 3) uint8 RGB
    cnn_fallback : bool
        When the fast HOG detector finds no face, try dlib's CNN detector (about 1 s more).

    Returns
    -------
    FaceDetection
        The largest face's landmarks, and the box of every face counted (largest first), with the same
        answer whether a prefetch child (:func:`prefetch_landmarks`) or this process detected them.

    Raises
    ------
    NoFaceError
        No face found.
    ValueError
        ``image`` is not an ``(H, W, 3)`` uint8 array.
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"face detection needs an (H, W, 3) uint8 RGB image, got {image.shape} {image.dtype}")
    prefetched = _claim_prefetch(image, cnn_fallback)
    if prefetched is not None:
        return prefetched
    return _detect_here(image, cnn_fallback)


def _detect_here(image: np.ndarray, cnn_fallback: bool) -> FaceDetection:
    """:func:`detect_face` in this process."""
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
    # two faces both seen well enough to be detected do not overlap: a box on this face's landmarks is part of it
    counted = [faces[0]] + [f for f in faces[1:] if not _covers_any(f["box"], points)]
    return FaceDetection(points=points, boxes=np.array([f["box"] for f in counted], np.float64).reshape(-1, 4),
                         scores=np.array([f["score"] for f in counted], np.float64), detector=faces[0]["detector"])


def _covers_any(box, points: np.ndarray) -> bool:
    """Whether any of ``points`` lies inside ``box`` (left, top, right, bottom)."""
    left, top, right, bottom = box
    x, y = points[:, 0], points[:, 1]
    return bool(np.any((x >= left) & (x <= right) & (y >= top) & (y <= bottom)))


def _as_reply(found: FaceDetection) -> dict:
    """A detection as the prefetch child's JSON (floats round-trip exactly through ``json``)."""
    return {"points": found.points.tolist(), "boxes": found.boxes.tolist(), "scores": found.scores.tolist(),
            "detector": found.detector}


def _from_reply(reply: dict) -> FaceDetection | None:
    """The detection of a child's reply; None when it is not a whole one."""
    try:
        points = np.asarray(reply["points"], np.float64)
        boxes = np.asarray(reply["boxes"], np.float64).reshape(-1, 4)
        scores = np.asarray(reply["scores"], np.float64)
        detector = str(reply["detector"])
    except (KeyError, TypeError, ValueError):
        return None
    if points.shape != (68, 2) or not len(boxes) or scores.shape != (len(boxes),):
        return None
    return FaceDetection(points=points, boxes=boxes, scores=scores, detector=detector)


# --------------------------------------------------------------------------- detection ahead of time
#: Seconds a prefetch may take before its process is killed and the photo is detected in this one.
PREFETCH_TIMEOUT = 300.0

_PREFETCHES: list["_Prefetch"] = []
_PREFETCH_LOCK = threading.Lock()


def prefetch_landmarks(image: np.ndarray, *, cnn_fallback: bool = True) -> bool:
    """Start detecting the landmarks of ``image`` in a separate process, now.

    Loading dlib's models takes most of a detection (the 68-point model is 100 MB) and holds
    the interpreter lock, so a caller with other work before the fit (imports, the model file)
    starts it here; the child runs this module's own detection, and a later :func:`detect_face` (or
    :func:`detect_landmarks`) of an equal image (same shape and pixels) returns the child's answer,
    so the landmarks and face boxes are the ones this process would have found. If the child fails,
    it detects here as before. Returns False when no process could be started.
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        return False
    try:
        proc = subprocess.Popen(child_command("_prefetch_child"), stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=subprocess.DEVNULL, env=child_environment())
    except OSError:
        return False
    _adopt(_Prefetch(proc, cnn_fallback, image=image))
    return True


def adopt_prefetch(proc: subprocess.Popen, *, cnn_fallback: bool = True) -> None:
    """Take over a child started by the caller on ``child_command("prefetch_file_child") + [path,
    max_pixels or "none"]`` (``facefit fit`` starts it before it imports numpy): the child decodes
    the photo itself with :func:`engine.io.load_image` and answers with a digest of its pixels,
    which a later :func:`detect_face` compares with the image it is given."""
    _adopt(_Prefetch(proc, cnn_fallback))


def child_command(entry: str) -> list:
    """The command of a prefetch child running this module's ``entry``."""
    return [sys.executable, "-c", f"from engine.landmarks._detect import {entry}; {entry}()"]


def child_environment() -> dict:
    """The environment of a prefetch child: this one, with this package importable."""
    package_root = str(Path(__file__).resolve().parents[2])
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (package_root, env.get("PYTHONPATH")) if p)
    return env


def _adopt(job: "_Prefetch") -> None:
    with _PREFETCH_LOCK:
        _PREFETCHES.append(job)


def _digest(image: np.ndarray) -> str:
    return hashlib.blake2b(np.ascontiguousarray(image).data, digest_size=20).hexdigest()


class _Prefetch:
    """One child process detecting one photo, given its pixels (``image``) or reading the photo
    itself (then it names a digest of the pixels it read); its reply is read by a thread."""

    def __init__(self, proc: subprocess.Popen, cnn_fallback: bool, image: np.ndarray | None = None) -> None:
        self.proc, self.cnn_fallback = proc, bool(cnn_fallback)
        self.shape = None if image is None else image.shape
        self.pixels = None if image is None else np.ascontiguousarray(image).tobytes()   # the claim compares them
        self.reply: dict | None = None
        self.thread = threading.Thread(target=self._talk, name="landmark-prefetch", daemon=True)
        self.thread.start()

    def _talk(self) -> None:
        message = None
        if self.pixels is not None:
            header = {"shape": list(self.shape), "cnn_fallback": self.cnn_fallback}
            message = json.dumps(header).encode() + b"\n" + self.pixels
        try:
            out, _ = self.proc.communicate(message, timeout=PREFETCH_TIMEOUT)
            if self.proc.returncode == 0:
                self.reply = json.loads(out.decode("utf-8"))
        except Exception:  # timeout, a broken pipe, garbage: detected in this process instead
            self.kill()

    def matches(self, image: np.ndarray, cnn_fallback: bool) -> bool:
        """Whether this prefetch is of ``image`` (a child that read the photo itself: waits for it)."""
        if bool(cnn_fallback) != self.cnn_fallback:
            return False
        if self.pixels is not None:
            return image.shape == self.shape and np.array_equal(
                np.frombuffer(self.pixels, np.uint8).reshape(self.shape), image)
        self.thread.join()
        reply = self.reply or {}
        return reply.get("shape") == list(image.shape) and reply.get("digest") == _digest(image)

    def result(self) -> FaceDetection | None:
        """The child's detection, None if it failed; raises its :class:`NoFaceError`."""
        self.thread.join()
        reply = self.reply or {}
        if reply.get("error") == "NoFaceError":
            raise NoFaceError(reply.get("message", "no face found"))
        return _from_reply(reply)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def prefetch_pending() -> bool:
    """Whether a prefetch has not answered yet (its child is still detecting)."""
    with _PREFETCH_LOCK:
        return any(job.thread.is_alive() for job in _PREFETCHES)


def _claim_prefetch(image: np.ndarray, cnn_fallback: bool) -> FaceDetection | None:
    """The detection a prefetch of an equal image made (it is then used up), or None."""
    with _PREFETCH_LOCK:
        jobs = list(_PREFETCHES)
    for job in jobs:
        if job.matches(image, cnn_fallback):
            with _PREFETCH_LOCK:
                if job not in _PREFETCHES:     # another thread claimed it meanwhile
                    continue
                _PREFETCHES.remove(job)
            return job.result()
    return None


def _prefetch_child() -> None:
    """The child of :func:`prefetch_landmarks`: a header line and the pixels on stdin, a JSON reply on stdout."""
    stdin = sys.stdin.buffer
    header = json.loads(stdin.readline())
    shape = tuple(int(n) for n in header["shape"])
    pixels = stdin.read(int(np.prod(shape)))
    _reply(np.frombuffer(pixels, np.uint8).reshape(shape).copy(), bool(header["cnn_fallback"]), {})


def prefetch_file_child() -> None:
    """The child of :func:`adopt_prefetch`: ``argv`` = photo path, max pixels (or "none"); it reads the
    photo as the parent does and names the digest of its pixels in the reply."""
    from engine.io import load_image

    path, max_pixels = sys.argv[1], sys.argv[2]
    try:
        image = load_image(path, max_pixels=None if max_pixels == "none" else int(max_pixels))
    except Exception as exc:  # the parent reports it when it reads the photo
        sys.stdout.write(json.dumps({"error": type(exc).__name__}))
        return
    _reply(image, True, {"shape": list(image.shape), "digest": _digest(image)})


def _reply(image: np.ndarray, cnn_fallback: bool, reply: dict) -> None:
    try:
        reply.update(_as_reply(_detect_here(image, cnn_fallback)))
    except NoFaceError as exc:
        reply.update(error="NoFaceError", message=str(exc))
    sys.stdout.write(json.dumps(reply))
    sys.stdout.flush()


@atexit.register
def discard_prefetches() -> None:
    """End the prefetches nobody claimed (the fit failed before its landmarks); also at exit."""
    with _PREFETCH_LOCK:
        jobs, _PREFETCHES[:] = list(_PREFETCHES), []
    for job in jobs:
        job.kill()
