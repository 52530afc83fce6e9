"""Checking and parsing user-supplied 68-point landmarks (iBUG ``.pts`` or a JSON array)."""

from __future__ import annotations

import json
import os
from typing import Sequence

import numpy as np

from engine.io import read_pts

N_LANDMARKS = 68


def validate_landmarks(points, image_shape: Sequence[int] | None) -> np.ndarray:
    """Check 68 landmarks and return them as a ``(68, 2)`` float64 array.

    Parameters
    ----------
    points : array_like
        68 ``[x, y]`` pairs in 0-based pixel coordinates (x right, y down, integer values at
        pixel centres).
    image_shape : (H, W) or (H, W, C), optional
        When given, every point must lie on the image: ``-0.5 <= x <= W - 0.5`` and
        ``-0.5 <= y <= H - 0.5`` (the outer edges of the border pixels).

    Raises
    ------
    ValueError
        Wrong count or layout ("expected 68 landmarks, got 67"), NaN or infinite values, or a
        point outside the image; the message names the first offending landmark by its 1-based
        number, as in ``.pts`` files (landmark 1 is the first of the 68).
    """
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError("landmarks must be 68 pairs of numbers [x, y]") from None
    if arr.ndim != 2 or arr.shape[1] != 2:
        if arr.ndim == 2:
            raise ValueError(f"each landmark must be a pair [x, y], got rows of {arr.shape[1]} values")
        count = arr.shape[0] if arr.ndim >= 1 else 0
        raise ValueError(f"landmarks must be a list of 68 [x, y] pairs, got an array of shape {arr.shape} "
                         f"({count} entries)")
    if arr.shape[0] != N_LANDMARKS:
        raise ValueError(f"expected {N_LANDMARKS} landmarks, got {arr.shape[0]}")
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"landmark {i + 1} (1-based) is not a finite number ({arr[i, 0]}, {arr[i, 1]}); "
                         f"{int(bad.sum())} landmark(s) are NaN or infinite")
    if image_shape is not None:
        height, width = int(image_shape[0]), int(image_shape[1])
        outside = ((arr[:, 0] < -0.5) | (arr[:, 0] > width - 0.5)
                   | (arr[:, 1] < -0.5) | (arr[:, 1] > height - 0.5))
        if outside.any():
            i = int(np.flatnonzero(outside)[0])
            raise ValueError(f"landmark {i + 1} (1-based) at (x={arr[i, 0]:g}, y={arr[i, 1]:g}) is outside the "
                             f"{width}x{height} image ({int(outside.sum())} point(s) outside); x, y are 0-based "
                             "pixels from the top left (JSON landmarks are 0-based, .pts files 1-based)")
    return np.ascontiguousarray(arr)


def parse_landmarks(data, image_shape: Sequence[int] | None = None) -> np.ndarray:
    """Parse landmarks given as an iBUG ``.pts`` file or a JSON array of 68 ``[x, y]``.

    Parameters
    ----------
    data : bytes, str or path-like
        The file content (bytes or text), or a path to the file (``os.PathLike``). The format
        is recognised from the content: text whose first non-blank character is ``[`` (or
        ``{"landmarks": [...]}``) is JSON, anything else is read as ``.pts``.
    image_shape : (H, W[, C]), optional
        Validate that the points lie on an image of this shape.

    Returns
    -------
    numpy.ndarray
        ``(68, 2)`` float64, **0-based** pixel coordinates.

    Notes
    -----
    The two formats count pixels differently. iBUG ``.pts`` files are **1-based** (the centre
    of the top-left pixel is (1, 1)), so 1 is subtracted (``engine.io.read_pts``). JSON arrays
    are taken as **0-based** pixel coordinates (facefit's, OpenCV's and dlib's convention: the
    centre of the top-left pixel is (0, 0)) and used as they are.
    """
    if isinstance(data, os.PathLike):
        with open(data, "rb") as fh:
            data = fh.read()
    if isinstance(data, (bytes, bytearray, memoryview)):
        try:
            text = bytes(data).decode("utf-8-sig")
        except UnicodeDecodeError:
            raise ValueError("the landmarks file is not text: send an iBUG .pts file or a JSON array of "
                             "68 [x, y] pairs") from None
    elif isinstance(data, str):
        text = data
    else:
        raise TypeError(f"parse_landmarks takes bytes, text or a path, not {type(data).__name__}")
    stripped = text.lstrip()
    if not stripped:
        raise ValueError("the landmarks file is empty: send an iBUG .pts file or a JSON array of 68 [x, y] pairs")
    if stripped[0] in "[{":
        try:
            obj = json.loads(stripped)
        except json.JSONDecodeError as exc:
            raise ValueError(f"the landmarks look like JSON but do not parse: {exc.msg} at line {exc.lineno} "
                             f"column {exc.colno}") from None
        if isinstance(obj, dict):
            if "landmarks" not in obj:
                raise ValueError("a JSON landmarks object needs a 'landmarks' key holding 68 [x, y] pairs")
            obj = obj["landmarks"]
        if not isinstance(obj, list) or not all(isinstance(p, list) for p in obj):
            raise ValueError("JSON landmarks must be an array of 68 [x, y] pairs, e.g. [[120.5, 200.0], ...]")
        if not all(len(p) == 2 and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in p)
                   for p in obj):
            raise ValueError("every JSON landmark must be a pair of numbers [x, y]")
        points = np.array(obj, dtype=np.float64).reshape(-1, 2)
    else:
        if "{" not in text:
            raise ValueError("unrecognised landmarks format: send an iBUG .pts file (points between '{' and '}') "
                             "or a JSON array of 68 [x, y] pairs")
        points = read_pts(text.encode("utf-8"), n_points=None)
    return validate_landmarks(points, image_shape)
