"""The API's image check (``service.inputs.check_image``) against the engine's full decode.

The check decodes a JPEG at 1/8 scale; it must refuse exactly the files the full decode
(``engine.io.load_image``, what the worker runs) refuses, and report the same upright size.
"""

from __future__ import annotations

import io
import random

import numpy as np
import pytest
from PIL import Image

from engine.io import ImageError, load_image
from service.errors import Problem
from service.inputs import check_image

MAX_PIXELS, MAX_BYTES = 40_000_000, 15 * 1024 * 1024


def _jpeg(array: np.ndarray, orientation: int | None = None, **kw) -> bytes:
    buf = io.BytesIO()
    if orientation is not None:
        exif = Image.Exif()
        exif[0x0112] = orientation
        kw["exif"] = exif.tobytes()
    Image.fromarray(array).save(buf, "JPEG", **kw)
    return buf.getvalue()


def _full(data: bytes):
    """What the full decode says: the upright (width, height), or that it refuses the file."""
    try:
        image = load_image(data, max_pixels=MAX_PIXELS)
    except ImageError:
        return "refused"
    return image.shape[1], image.shape[0]


def _checked(data: bytes):
    try:
        return check_image(data, MAX_PIXELS, MAX_BYTES)
    except Problem as exc:
        assert exc.status in (415, 422) and exc.detail, (exc.status, exc.detail)
        return "refused"


@pytest.fixture(scope="module")
def jpegs(shared):
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 255, (301, 457, 3), np.uint8)
    return {
        "dev photo": (shared / "data" / "benchmark" / "dev" / "face_00_frontal.jpg").read_bytes(),
        "baseline": _jpeg(noise),
        "progressive": _jpeg(noise, progressive=True),
        "4:4:4": _jpeg(noise, subsampling=0),
        "grayscale": _jpeg(noise[..., 0]),
        "cmyk": _cmyk(noise),
        "exif 6": _jpeg(noise, orientation=6),
        "exif 8 progressive": _jpeg(noise, orientation=8, progressive=True),
    }


def _cmyk(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(array).convert("CMYK").save(buf, "JPEG")
    return buf.getvalue()


def test_good_jpegs_give_the_full_decodes_upright_size(jpegs):
    for name, data in jpegs.items():
        assert _checked(data) == _full(data) != "refused", name


@pytest.mark.parametrize("size", [(85, 81), (81, 85), (88, 88), (1, 9), (9, 1), (16, 9)])
@pytest.mark.parametrize("orientation", [None, 1, 6, 8, 3])
def test_orientation_and_sizes_not_divisible_by_8(size, orientation):
    """85 x 81 is 11 x 11 at 1/8 scale: the small decode cannot tell a turn, so it decodes in full."""
    w, h = size
    data = _jpeg(np.full((h, w, 3), 128, np.uint8), orientation)
    assert _checked(data) == _full(data) != "refused"


def test_damaged_jpegs_are_refused_exactly_when_the_full_decode_refuses_them(jpegs):
    rng = random.Random(1)
    refused = 0
    for name, base in jpegs.items():
        sos = base.rfind(b"\xff\xda")
        for trial in range(60):
            d = bytearray(base)
            mode = trial % 5
            if mode == 0:    # random bytes anywhere
                for _ in range(rng.randint(1, 20)):
                    d[rng.randrange(2, len(d))] = rng.randrange(256)
            elif mode == 1:  # garbage over part of the entropy-coded data
                i = rng.randrange(sos + 20, len(d) - 100)
                d[i:i + 50] = bytes(rng.randrange(256) for _ in range(50))
            elif mode == 2:  # a stray marker in the scan
                i = rng.randrange(sos + 20, len(d) - 10)
                d[i:i + 2] = bytes([0xFF, rng.choice([0xD0, 0xD9, 0xC4, 0xDB, 0xDA, 0xC0, 0xFE])])
            elif mode == 3:  # the headers (tables, frame size, components)
                for _ in range(rng.randint(1, 4)):
                    d[rng.randrange(2, sos + 10)] = rng.randrange(256)
            else:            # cut off
                d = d[:rng.randrange(10, len(d))]
            data = bytes(d)
            expected = _full(data)
            assert _checked(data) == expected, (name, trial)
            refused += expected == "refused"
    assert refused > 50  # the damage was real often enough to mean something


@pytest.mark.parametrize("kind", ["heic", "avif"])
def test_phone_photos_give_the_upright_size(phone_photos, kind):
    assert _checked(phone_photos[kind]) == _full(phone_photos[kind]) == (400, 512)


@pytest.mark.parametrize("kind", ["heic", "avif"])
def test_damaged_phone_photos_are_refused_with_a_message(phone_photos, kind):
    """Damage in the boxes (sizes, item tables, properties) or the coded data, or a cut: every outcome is an
    image or a 4xx with its detail (``_checked``), never another exception (which would be a 500)."""
    base = phone_photos[kind]
    mdat = base.find(b"mdat")
    rng = random.Random(2)
    refused = 0
    for trial in range(120):
        d = bytearray(base)
        mode = trial % 3
        if mode == 0:    # the header boxes (ftyp, meta: item info, locations, properties)
            for _ in range(rng.randint(1, 6)):
                d[rng.randrange(0, mdat)] = rng.randrange(256)
        elif mode == 1:  # the coded data
            i = rng.randrange(mdat + 4, len(d) - 60)
            d[i:i + 50] = bytes(rng.randrange(256) for _ in range(50))
        else:            # cut off
            d = d[:rng.randrange(10, len(d))]
        data = bytes(d)
        expected = _full(data)
        assert _checked(data) == expected, (kind, trial)
        refused += expected == "refused"
    assert refused > 40
