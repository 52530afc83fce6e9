"""Turning an untrusted upload into a checked photo and landmarks, or a :class:`Problem` saying what to fix.

Its imports (OpenCV, the engine's image and landmark readers) are at module level so that they
are part of the API's start-up heap, which ``service.app`` freezes out of the garbage collector's sight.
"""

from __future__ import annotations

import cv2
import numpy as np

from engine.io import FORMATS_TEXT, ImageError, load_image, read_image_header, sniff_format
from engine.io import check_complete
from engine.landmarks import parse_landmarks as _engine_parse_landmarks

from .errors import Problem


def check_image(data: bytes, max_pixels: int, max_bytes: int) -> tuple[int, int]:
    """Sniff, size-check and decode the image; return ``(width, height)`` after EXIF orientation.

    Decoding it here is what lets the API refuse a truncated or corrupt file with a 422 at once
    instead of a failed job minutes later. A JPEG is decoded at 1/8 scale: libjpeg still reads and
    entropy-decodes every block of every scan (so it refuses the same files as a full decode) but
    skips most of the inverse DCT, the upsampling and the colour conversion, and holds 1/64 of the
    pixels. PNG, WebP, HEIC and AVIF decoders cannot scale while decoding, so those are decoded in full
    (a 12 MP HEIC takes about 1 s, against 0.03 s for a 12 MP JPEG at 1/8 scale).
    """
    if len(data) == 0:
        raise Problem(422, "empty-image", "Empty image",
                      f"the image part is empty (0 bytes); attach a {FORMATS_TEXT} photo as 'image'")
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
        if header.format == "jpeg":
            size = _jpeg_decoded_size(data, header)
            if size is not None:
                return size
        image = load_image(data, max_pixels=max_pixels)
    except ImageError as exc:
        raise Problem(422, "invalid-image", "Invalid image", str(exc)) from None
    return int(image.shape[1]), int(image.shape[0])


def _jpeg_decoded_size(data: bytes, header) -> tuple[int, int] | None:
    """Decode the JPEG at 1/8 scale with the checks of ``engine.io.load_image``; return the full
    ``(width, height)`` after EXIF orientation, or ``None`` when the small image cannot tell whether
    the orientation turned it (non-square, both sides the same in eighths: decode in full)."""
    check_complete(data, "jpeg")  # truncation: libjpeg would pad a cut-off file with grey
    try:
        small = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_REDUCED_COLOR_8)
    except cv2.error as exc:
        raise ImageError(f"corrupt JPEG: the decoder failed ({str(exc).strip()[:120]})") from exc
    if small is None:
        raise ImageError("corrupt JPEG: its header is readable but the image data cannot be decoded; "
                         "re-export or re-upload it")
    w, h = header.width, header.height
    upright, turned = (-(-h // 8), -(-w // 8)), (-(-w // 8), -(-h // 8))  # libjpeg rounds scaled sizes up
    if small.shape[:2] not in (upright, turned):
        raise ImageError(f"corrupt JPEG: the header says {w}x{h} but {small.shape[1] * 8}x{small.shape[0] * 8} "
                         "pixels (at 1/8 scale) were decoded")
    if upright == turned:
        return (w, h) if w == h else None
    return (w, h) if small.shape[:2] == upright else (h, w)


def _too_large(max_bytes: int) -> Problem:
    return Problem(413, "upload-too-large", "Upload too large",
                   f"the upload is larger than the limit of {max_bytes / 1024 / 1024:g} MB "
                   f"({max_bytes} bytes); send a smaller (downscaled or more compressed) photo",
                   max_bytes=max_bytes)


def parse_landmarks(raw: bytes | str, width: int, height: int) -> list[list[float]]:
    """Landmarks from an iBUG ``.pts`` file (1-based) or a JSON array of 68 ``[x, y]`` (0-based pixels).

    Parsing and checks are :func:`engine.landmarks.parse_landmarks`' (exactly 68 points, finite,
    inside the ``width`` x ``height`` image); its message becomes the 422's detail. Returns 0-based
    pixel coordinates.
    """
    try:
        return _engine_parse_landmarks(raw, (height, width)).tolist()
    except ValueError as exc:
        raise Problem(422, "invalid-landmarks", "Invalid landmarks", str(exc)) from None


__all__ = ["check_image", "parse_landmarks", "read_image_header", "ImageError"]
