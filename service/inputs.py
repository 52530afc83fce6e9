"""Turning an untrusted upload into a checked photo and landmarks, or a :class:`Problem` saying what to fix."""

from __future__ import annotations

import json

import numpy as np

from .errors import Problem

N_LANDMARKS = 68


def check_image(data: bytes, max_pixels: int, max_bytes: int) -> tuple[int, int]:
    """Sniff, size-check and fully decode the image; return ``(width, height)`` after EXIF orientation.

    Decoding the whole image here (a few ms for a phone photo) is what lets the API refuse a
    truncated or corrupt file with a 422 at once instead of a failed job minutes later.
    """
    from engine.io import ImageError, load_image, read_image_header, sniff_format

    if len(data) == 0:
        raise Problem(422, "empty-image", "Empty image",
                      "the image part is empty (0 bytes); attach a JPEG, PNG or WebP photo as 'image'")
    if len(data) > max_bytes:
        raise _too_large(max_bytes)
    try:
        sniff_format(data)
    except ImageError as exc:
        raise Problem(415, "unsupported-image-type", "Unsupported image type", str(exc)) from None
    try:
        header = read_image_header(data)
    except ImageError as exc:
        raise Problem(422, "invalid-image", "Invalid image", str(exc)) from None
    if header.pixels > max_pixels:
        raise Problem(422, "image-too-many-pixels", "Image has too many pixels",
                      f"the image is {header.width}x{header.height} = {header.pixels / 1e6:.1f} megapixels, "
                      f"more than the limit of {max_pixels / 1e6:g} megapixels; downscale it and upload again",
                      width=header.width, height=header.height, max_pixels=max_pixels)
    try:
        image = load_image(data, max_pixels=max_pixels)
    except ImageError as exc:
        raise Problem(422, "invalid-image", "Invalid image", str(exc)) from None
    return int(image.shape[1]), int(image.shape[0])


def _too_large(max_bytes: int) -> Problem:
    return Problem(413, "upload-too-large", "Upload too large",
                   f"the upload is larger than the limit of {max_bytes / 1024 / 1024:g} MB "
                   f"({max_bytes} bytes); send a smaller (downscaled or more compressed) photo",
                   max_bytes=max_bytes)


def parse_landmarks(raw: bytes | str, width: int, height: int) -> list[list[float]]:
    """Landmarks from an iBUG ``.pts`` file (1-based) or a JSON array of 68 ``[x, y]`` (0-based pixels).

    Returns 0-based pixel coordinates, checked: exactly 68 points, all finite, inside the image.
    """
    text = raw.decode("utf-8", errors="replace") if isinstance(raw, bytes) else raw
    stripped = text.strip()
    if not stripped:
        raise _bad_landmarks("the landmarks part is empty; send a .pts file or a JSON array of 68 [x, y], or "
                             "leave the field out to detect landmarks automatically")
    if stripped[0] in "[{":
        try:
            value = json.loads(stripped)
        except json.JSONDecodeError as exc:
            raise _bad_landmarks(f"the landmarks are not valid JSON ({exc.msg} at character {exc.pos})") from None
        if isinstance(value, dict):
            value = value.get("landmarks", value.get("points"))
        if not isinstance(value, list) or not all(isinstance(p, list) and len(p) == 2 for p in value):
            raise _bad_landmarks("JSON landmarks must be an array of 68 [x, y] pairs (0-based pixels)")
        try:
            points = np.array([[_number(x), _number(y)] for x, y in value], dtype=np.float64).reshape(-1, 2)
        except (TypeError, ValueError):
            raise _bad_landmarks("every landmark must be two numbers [x, y]") from None
    else:
        from engine.io import read_pts

        try:
            points = read_pts(text.encode("utf-8"), n_points=None)
        except ValueError as exc:
            raise _bad_landmarks(f"unreadable .pts landmarks: {exc}") from None
    return validate_points(points, width, height).tolist()


def _number(value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise TypeError("not a number")
    return float(value)  # json.loads turns NaN/Infinity into floats; they are caught below


def validate_points(points: np.ndarray, width: int, height: int) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2 or len(points) != N_LANDMARKS:
        raise _bad_landmarks(f"expected {N_LANDMARKS} landmarks (the iBUG 68-point layout), got {len(points)}")
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        ids = ", ".join(str(i + 1) for i in np.flatnonzero(bad)[:5])
        raise _bad_landmarks(f"landmarks must be finite numbers; point(s) {ids} (1-based) are NaN or infinite")
    # pixel centres are integers, so the image covers [-0.5, W - 0.5] × [-0.5, H - 0.5]
    outside = ((points[:, 0] < -0.5) | (points[:, 0] > width - 0.5) |
               (points[:, 1] < -0.5) | (points[:, 1] > height - 0.5))
    if outside.any():
        i = int(np.flatnonzero(outside)[0])
        raise _bad_landmarks(f"{int(outside.sum())} landmark(s) lie outside the {width}x{height} image, e.g. "
                             f"point {i + 1} at ({points[i, 0]:.1f}, {points[i, 1]:.1f}) (0-based pixels); JSON "
                             "landmarks are 0-based, .pts files 1-based")
    return points


def _bad_landmarks(detail: str) -> Problem:
    return Problem(422, "invalid-landmarks", "Invalid landmarks", detail)


__all__ = ["check_image", "parse_landmarks", "validate_points"]
