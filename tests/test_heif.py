"""HEIC/HEIF and AVIF photos (``engine.io``): orientation, EXIF focal, the pixel limit before decoding, and
truncated or corrupt files refused with a message. The files are made from a shared photo at test time
(``phone_photos`` in conftest)."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import PHONE_FOCAL_35
from engine.io import ImageError, load_image, read_exif_focal, read_image_header, sniff_format
from engine.io._exif import FULL_FRAME_DIAGONAL_MM
from engine.io._isobmff import brands, exif_tiff


@pytest.mark.parametrize("kind", ["heic", "avif"])
def test_phone_photo_decodes_upright(phone_photos, kind):
    data = phone_photos[kind]
    assert sniff_format(data) == {"heic": "heif", "avif": "avif"}[kind]
    header = read_image_header(data)
    assert (header.width, header.height) == (512, 400)          # stored turned: the coded size is landscape
    image = load_image(data)
    upright = phone_photos["upright"]
    # portrait: the file's turn applied once (not left out, not again from the EXIF tag that says it too)
    assert image.shape == upright.shape == (512, 400, 3) and image.dtype == np.uint8
    assert np.abs(image.astype(int) - upright).mean() < 4


@pytest.mark.parametrize("kind", ["heic", "avif"])
def test_phone_photo_focal_from_exif(phone_photos, kind):
    got = read_exif_focal(phone_photos[kind], (512, 400))
    assert got is not None and got.source == "exif:FocalLengthIn35mmFilm"
    assert got.focal_px == pytest.approx(PHONE_FOCAL_35 * np.hypot(512, 400) / FULL_FRAME_DIAGONAL_MM)
    assert exif_tiff(phone_photos[kind])[:2] in (b"II", b"MM")


def test_heic_pixel_limit_before_decoding(phone_photos):
    data = bytearray(phone_photos["heic"])
    with pytest.raises(ImageError, match=r"512x400 = 0.2 megapixels, more than the limit of 0.1 megapixels"):
        load_image(bytes(data), max_pixels=100_000)
    # a crafted header: the primary image's 'ispe' says 50,000 x 50,000; never decoded
    at = data.find(b"ispe") + 8
    data[at:at + 8] = (50_000).to_bytes(4, "big") * 2
    assert read_image_header(bytes(data)).pixels == 2_500_000_000
    with pytest.raises(ImageError, match="50000x50000 = 2500.0 megapixels"):
        load_image(bytes(data))


def test_truncated_and_corrupt_heic_refused(phone_photos):
    data = phone_photos["heic"]
    for cut in (len(data) - 10, len(data) // 2, 40):
        with pytest.raises(ImageError, match=r"truncated HEIC: the file ends inside .*re-export or re-upload"):
            load_image(data[:cut])
    with pytest.raises(ImageError, match="truncated AVIF"):
        load_image(phone_photos["avif"][:-10])
    coded = bytearray(data)
    start = data.find(b"mdat") + 4
    coded[start:start + 8] = b"\xff" * 8                        # the first NAL unit's length
    with pytest.raises(ImageError, match=r"corrupt HEIC: the decoder failed \(.*NAL"):
        load_image(bytes(coded))
    no_meta = data.replace(b"meta", b"xeta", 1)
    with pytest.raises(ImageError, match="corrupt HEIC: it has no 'meta' box"):
        load_image(no_meta)


def test_other_iso_media_is_named():
    mp4 = b"\x00\x00\x00\x18ftypmp42\x00\x00\x00\x00mp42isom" + b"\x00" * 16
    assert brands(mp4) == ["mp42", "mp42", "isom"]
    with pytest.raises(ImageError, match=r"not a JPEG, PNG, WebP, HEIC/HEIF or AVIF image.*brand 'mp42'"):
        load_image(mp4)
