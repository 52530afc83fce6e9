"""The focal length from EXIF (``engine.io``)."""

from __future__ import annotations

import io

import numpy as np
import pytest


def _jpeg_with_exif(tags: dict, size=(120, 80)) -> bytes:
    from PIL import Image

    img = Image.new("RGB", size, (120, 90, 60))
    exif = Image.Exif()
    ifd = exif.get_ifd(0x8769)
    ifd.update(tags)
    buf = io.BytesIO()
    img.save(buf, "JPEG", exif=exif)
    return buf.getvalue()


def test_exif_focal_from_35mm_equivalent():
    from engine.io._exif import FULL_FRAME_DIAGONAL_MM, read_exif_focal

    data = _jpeg_with_exif({0xA405: 28})
    got = read_exif_focal(data, (80, 120))
    assert got is not None and got.source == "exif:FocalLengthIn35mmFilm"
    assert got.focal_px == pytest.approx(28 * np.hypot(120, 80) / FULL_FRAME_DIAGONAL_MM)


def test_exif_focal_from_focal_plane_resolution():
    from engine.io._exif import read_exif_focal

    # 4.25 mm lens, 1000 px per cm on the sensor, sensor 4000 px wide; the file is 120 px wide
    data = _jpeg_with_exif({0x920A: 4.25, 0xA20E: 1000.0, 0xA210: 3, 0xA002: 4000, 0xA003: 3000})
    got = read_exif_focal(data, (80, 120))
    assert got is not None and got.source == "exif:FocalLength"
    assert got.focal_px == pytest.approx(4.25 * 100.0 * 120 / 4000)


def test_exif_absent_or_not_a_jpeg():
    from engine.io._exif import read_exif_focal

    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (32, 32)).save(buf, "JPEG")
    assert read_exif_focal(buf.getvalue(), (32, 32)) is None
    assert read_exif_focal(b"\x89PNG\r\n\x1a\n" + b"\0" * 40, (32, 32)) is None
    assert read_exif_focal(b"\xff\xd8\xff\xe1\x00\x10Exif\x00\x00MM\x00*", (32, 32)) is None
