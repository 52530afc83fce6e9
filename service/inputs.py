"""Turning an untrusted upload into a checked photo and landmarks, or a :class:`Problem` saying what to fix."""

from __future__ import annotations

from .errors import Problem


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

    Parsing and checks are :func:`engine.landmarks.parse_landmarks`' (exactly 68 points, finite,
    inside the ``width`` x ``height`` image); its message becomes the 422's detail. Returns 0-based
    pixel coordinates.
    """
    from engine.landmarks import parse_landmarks as engine_parse

    try:
        return engine_parse(raw, (height, width)).tolist()
    except ValueError as exc:
        raise Problem(422, "invalid-landmarks", "Invalid landmarks", str(exc)) from None


__all__ = ["check_image", "parse_landmarks"]
