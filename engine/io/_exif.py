"""The camera's focal length from a photo's EXIF (JPEG ``APP1``; HEIC and AVIF ``Exif`` item), in pixels of the
decoded image.

Two ways, in this order (CIPA DC-008, EXIF 2.3):

* ``FocalLengthIn35mmFilm`` (0xA405): the full-frame-equivalent focal length, which relates to the
  diagonal: ``f_px = f35 · diagonal_px / 43.27`` (43.27 mm is the 36 × 24 mm frame's diagonal);
* ``FocalLength`` (0x920A, mm) with ``FocalPlaneXResolution`` (0xA20E, pixels per
  ``FocalPlaneResolutionUnit``) scaled from the sensor's pixel width (``PixelXDimension``, or the
  larger dimension) to the decoded image's.

Nothing else is read; a file without these tags (most web images) gives None.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from . import _isobmff

FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)

_EXIF_IFD = 0x8769
_FOCAL_35 = 0xA405
_FOCAL = 0x920A
_FP_XRES = 0xA20E
_FP_UNIT = 0xA210
_PIXEL_X = 0xA002
_PIXEL_Y = 0xA003
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 1e-3}     # inch, cm, mm, µm
_TYPE_SIZE = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 7: 1, 9: 4, 10: 8, 11: 4, 12: 8}


@dataclass(frozen=True)
class ExifFocal:
    """A focal length read from EXIF: pixels of the decoded image and which tags gave it."""

    focal_px: float
    source: str            # "exif:FocalLengthIn35mmFilm" or "exif:FocalLength"
    focal_mm_35: float     # the full-frame equivalent (mm)


def _app1_exif(data: bytes) -> bytes | None:
    if data[:2] != b"\xff\xd8":
        return None
    pos, n = 2, len(data)
    while pos + 4 <= n:
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            pos += 2
            continue
        if marker in (0xDA, 0xD9):
            return None
        (length,) = struct.unpack(">H", data[pos + 2:pos + 4])
        payload = data[pos + 4:pos + 2 + length]
        if marker == 0xE1 and payload[:6] == b"Exif\x00\x00":
            return payload[6:]
        pos += 2 + length
    return None


def _ifd(tiff: bytes, offset: int, endian: str) -> dict[int, object]:
    """The tags of one IFD (only the numeric types we need), ``{tag: value}``."""
    out: dict[int, object] = {}
    if offset + 2 > len(tiff):
        return out
    (count,) = struct.unpack(endian + "H", tiff[offset:offset + 2])
    for i in range(count):
        e = offset + 2 + 12 * i
        if e + 12 > len(tiff):
            break
        tag, typ, num = struct.unpack(endian + "HHI", tiff[e:e + 8])
        size = _TYPE_SIZE.get(typ, 0) * num
        if size == 0 or num != 1:
            continue
        if size <= 4:
            raw = tiff[e + 8:e + 8 + size]
        else:
            (ptr,) = struct.unpack(endian + "I", tiff[e + 8:e + 12])
            raw = tiff[ptr:ptr + size]
            if len(raw) < size:
                continue
        if typ == 3:
            out[tag] = struct.unpack(endian + "H", raw)[0]
        elif typ in (4, 9):
            out[tag] = struct.unpack(endian + ("I" if typ == 4 else "i"), raw)[0]
        elif typ in (5, 10):
            a, b = struct.unpack(endian + ("II" if typ == 5 else "ii"), raw)
            out[tag] = a / b if b else 0.0
        elif typ in (11, 12):      # FLOAT / DOUBLE (some writers use them for the rationals)
            out[tag] = struct.unpack(endian + ("f" if typ == 11 else "d"), raw)[0]
    return out


def read_exif_focal(data: bytes, image_size: tuple[int, int]) -> ExifFocal | None:
    """The focal length in pixels of an image of ``image_size = (height, width)`` from its EXIF.

    Returns None when the file has no usable focal-length tags (or is not a JPEG, HEIC or AVIF).
    """
    try:
        data = bytes(data)
        tiff = _app1_exif(data) if data[:2] == b"\xff\xd8" else _isobmff.exif_tiff(data) if _isobmff.brand(data) else None
        if tiff is None or len(tiff) < 8:
            return None
        endian = {b"II": "<", b"MM": ">"}.get(tiff[:2])
        if endian is None:
            return None
        (ifd0,) = struct.unpack(endian + "I", tiff[4:8])
        tags = _ifd(tiff, ifd0, endian)
        if _EXIF_IFD in tags:
            tags.update(_ifd(tiff, int(tags[_EXIF_IFD]), endian))
    except (struct.error, IndexError, ValueError):
        return None
    h, w = int(image_size[0]), int(image_size[1])
    diag = math.hypot(w, h)
    f35 = tags.get(_FOCAL_35)
    if isinstance(f35, int) and f35 > 0:
        return ExifFocal(f35 * diag / FULL_FRAME_DIAGONAL_MM, "exif:FocalLengthIn35mmFilm", float(f35))
    f_mm, xres, unit = tags.get(_FOCAL), tags.get(_FP_XRES), tags.get(_FP_UNIT, 2)
    if f_mm and xres and unit in _UNIT_MM and f_mm > 0 and xres > 0:
        sensor_px = max(tags.get(_PIXEL_X, 0) or 0, tags.get(_PIXEL_Y, 0) or 0) or max(w, h)
        f_px = f_mm * xres / _UNIT_MM[unit] * max(w, h) / sensor_px
        return ExifFocal(f_px, "exif:FocalLength", f_px * FULL_FRAME_DIAGONAL_MM / diag)
    return None


def exif_focal_options(data: bytes, image_shape) -> dict:
    """Fit options ``{"focal", "focal_source"}`` from the photo's EXIF, or ``{}`` without it."""
    got = read_exif_focal(data, (int(image_shape[0]), int(image_shape[1])))
    return {} if got is None else {"focal": float(got.focal_px), "focal_source": got.source}


def exif_focal_for_photos(datas, shapes) -> dict:
    """The fit options of several photos' EXIF: one camera's focal when every photo says the same (the
    fit fixes it), else ``{}`` (each photo's focal estimated under the prior)."""
    found = [exif_focal_options(d, s) for d, s in zip(datas, shapes)]
    return found[0] if found and all(e == found[0] for e in found) else {}


__all__ = ["read_exif_focal", "exif_focal_options", "exif_focal_for_photos", "ExifFocal", "FULL_FRAME_DIAGONAL_MM"]
