"""Safe image loading: content sniffing, a pixel limit checked before decoding, truncation checks.

``load_image`` is what every entry point (command line, HTTP service, worker) uses to turn
untrusted bytes into an ``(H, W, 3)`` uint8 RGB array. It never trusts a file name: the
format is found from the first bytes (magic numbers), the image size is read from the
format's own header (PNG ``IHDR``, JPEG ``SOFn``, WebP ``VP8 ``/``VP8L``/``VP8X``, HEIC and AVIF
the primary image's ``ispe``, :mod:`engine.io._isobmff`) and compared with the pixel limit *before*
anything is decoded, so a small file declaring a huge image costs nothing. Truncated files are
refused before decoding too (OpenCV and libheif would otherwise return a partly grey picture
without complaint): a JPEG must end its entropy-coded data with an ``EOI`` marker, a PNG must
reach its ``IEND`` chunk with every chunk's CRC right, a WebP must hold as many bytes as its RIFF
header declares, a HEIC or AVIF every byte its boxes declare.

JPEG, PNG and WebP are decoded by OpenCV (``cv2.imdecode`` with ``IMREAD_COLOR_RGB``), which honours
the EXIF orientation tag of JPEGs, converts grayscale and palette images to three channels and
drops an alpha channel (the colour under transparent pixels is kept as stored). HEIC/HEIF (an
iPhone's default) is decoded by libheif through ``pillow-heif``, AVIF by Pillow's own AVIF plugin
(libavif); both apply the file's ``irot``/``imir``/``clap`` transforms, which is the orientation
HEIF defines (an iPhone writes the same turn into the EXIF tag too, which is therefore not applied
a second time).
"""

from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass
from typing import IO, Union

import numpy as np

from . import _isobmff

#: The pixel limit used when ``load_image`` is called with ``max_pixels=None``: 100 megapixels
#: (300 MB as RGB). Callers facing untrusted input pass their own, smaller limit.
DEFAULT_MAX_PIXELS = 100_000_000

ImageSource = Union[str, os.PathLike, bytes, bytearray, memoryview, IO[bytes]]


class ImageError(ValueError):
    """The input is not a usable image: wrong format, truncated, corrupt, or too many pixels.

    The message says what was found and what to do about it (the service maps it to a 4xx).
    """


@dataclass(frozen=True)
class ImageHeader:
    """What the header of an image file declares, read without decoding any pixels."""

    format: str  # "jpeg" | "png" | "webp" | "heif" | "avif"
    width: int
    height: int

    @property
    def pixels(self) -> int:
        return self.width * self.height


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

# A few other formats people upload, so the refusal can say what the file really is.
_OTHER_SIGNATURES = [
    (b"GIF87a", "a GIF image"),
    (b"GIF89a", "a GIF image"),
    (b"BM", "a BMP image"),
    (b"II*\x00", "a TIFF image"),
    (b"MM\x00*", "a TIFF image"),
    (b"%PDF", "a PDF document"),
    (b"PK\x03\x04", "a ZIP archive"),
    (b"\x1f\x8b", "a gzip archive"),
    (b"8BPS", "a Photoshop file"),
    (b"<?xml", "an XML/SVG text file"),
    (b"<svg", "an SVG text file"),
    (b"\x00\x00\x00\x0cjP  ", "a JPEG 2000 image"),
]


# --------------------------------------------------------------------------------------------
# header parsing (no pixel decoding)
# --------------------------------------------------------------------------------------------
#: The formats :func:`load_image` reads, as the messages name them.
FORMATS_TEXT = "JPEG, PNG, WebP, HEIC/HEIF or AVIF"
_FORMAT_NAMES = {"jpeg": "JPEG", "png": "PNG", "webp": "WebP", "heif": "HEIC", "avif": "AVIF"}


def sniff_format(data: bytes) -> str:
    """Return ``"jpeg"``, ``"png"``, ``"webp"``, ``"heif"`` or ``"avif"`` from the magic bytes, or raise ImageError.

    HEIF and AVIF are told apart by the brands of the ``ftyp`` box. The error message names what the
    bytes look like instead (GIF, TIFF, text, ...).
    """
    if len(data) == 0:
        raise ImageError(f"the image is empty (0 bytes): send a {FORMATS_TEXT} file")
    if data[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if data[:8] == _PNG_SIGNATURE:
        return "png"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    brand = _isobmff.brand(data)
    if brand is not None:
        return brand
    raise ImageError(f"not a {FORMATS_TEXT} image: the content looks like {_describe(data)}; "
                     f"send a {FORMATS_TEXT} file (the file name does not matter, the content does)")


def _describe(data: bytes) -> str:
    if data[4:8] == b"ftyp":
        brand = data[8:12].decode("latin-1", "replace")
        return f"an ISO media file of another kind (brand {brand!r}, e.g. a video)"
    for signature, name in _OTHER_SIGNATURES:
        if data.startswith(signature):
            return name
    if data[:4] == b"RIFF":
        return f"a RIFF file of type {data[8:12]!r}, not WebP"
    head = data[:512]
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        text = None
    if text is not None and all(c.isprintable() or c in "\r\n\t" for c in text):
        return f"text ({text[:40]!r}...)"
    return f"unknown binary data (first bytes {data[:8].hex(' ')})"


def read_image_header(data: bytes) -> ImageHeader:
    """Format and declared size of an encoded image, from its header only.

    Raises
    ------
    ImageError
        Unknown format, or a header that is cut short or inconsistent.
    """
    fmt = sniff_format(data)
    if fmt == "png":
        width, height = _png_size(data)
    elif fmt == "jpeg":
        width, height = _jpeg_size(data)
    elif fmt == "webp":
        width, height = _webp_size(data)
    else:
        width, height = _isobmff_size(data, fmt)
    if width <= 0 or height <= 0:
        raise ImageError(f"the {_FORMAT_NAMES[fmt]} header declares an empty image ({width}x{height})")
    return ImageHeader(fmt, width, height)


def _isobmff_size(data: bytes, fmt: str) -> tuple[int, int]:
    try:
        return _isobmff.primary_size(data)
    except _isobmff.BoxError as exc:
        raise _box_problem(fmt, exc) from None


def _box_problem(fmt: str, exc: Exception) -> ImageError:
    kind = "truncated" if str(exc).startswith("the file ends") else "corrupt"
    return ImageError(f"{kind} {_FORMAT_NAMES[fmt]}: {exc}; re-export or re-upload it")


def _png_size(data: bytes) -> tuple[int, int]:
    # signature (8) + chunk length (4) + b"IHDR" + width (4) + height (4)
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise ImageError("truncated or corrupt PNG: its IHDR header chunk is missing; re-export the image")
    width, height = struct.unpack(">II", data[16:24])
    return width, height


# JPEG start-of-frame markers (baseline, extended, progressive, lossless; Huffman and arithmetic).
_SOF_MARKERS = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
# Markers without a length field.
_STANDALONE_MARKERS = {0x01, 0xD0, 0xD1, 0xD2, 0xD3, 0xD4, 0xD5, 0xD6, 0xD7, 0xD8}


def _jpeg_segments(data: bytes):
    """Yield ``(marker, offset of segment payload, payload length)`` up to and including SOS."""
    pos = 2
    n = len(data)
    while True:
        # Markers may be preceded by any number of 0xFF fill bytes.
        while pos < n and data[pos] == 0xFF:
            pos += 1
        if pos >= n:
            raise ImageError("truncated JPEG: the file ends inside its headers; re-export or re-upload it")
        marker = data[pos]
        pos += 1
        if marker in _STANDALONE_MARKERS:
            continue
        if marker == 0xD9:
            raise ImageError("corrupt JPEG: it ends (EOI) before any image data")
        if pos + 2 > n:
            raise ImageError("truncated JPEG: the file ends inside its headers; re-export or re-upload it")
        (length,) = struct.unpack(">H", data[pos:pos + 2])
        if length < 2:
            raise ImageError(f"corrupt JPEG: segment 0xFF{marker:02X} has an invalid length {length}")
        if pos + length > n:
            raise ImageError("truncated JPEG: the file ends inside its headers; re-export or re-upload it")
        yield marker, pos + 2, length - 2
        if marker == 0xDA:  # start of scan: entropy-coded data follows
            return
        pos += length


def _jpeg_size(data: bytes) -> tuple[int, int]:
    size = None
    for marker, offset, length in _jpeg_segments(data):
        if marker in _SOF_MARKERS:
            if length < 5:
                raise ImageError("corrupt JPEG: its frame header (SOF) is too short")
            height, width = struct.unpack(">HH", data[offset + 1:offset + 5])
            if height == 0:
                raise ImageError("unsupported JPEG: its height is given after the image data (DNL marker); "
                                 "re-save it with a standard encoder")
            size = (width, height)
        elif marker == 0xDA and size is None:
            raise ImageError("corrupt JPEG: image data starts before any frame header (SOF)")
    if size is None:  # pragma: no cover - the loop above either returns at SOS or raises
        raise ImageError("corrupt JPEG: no frame header (SOF) found")
    return size


def _webp_size(data: bytes) -> tuple[int, int]:
    if len(data) < 30:
        raise ImageError("truncated WebP: the file is shorter than its headers; re-export or re-upload it")
    chunk = data[12:16]
    body = data[20:]
    if chunk == b"VP8 ":
        # 3-byte frame tag, start code 9d 01 2a, then 14-bit width and height (2 bits of scale each).
        if body[3:6] != b"\x9d\x01\x2a":
            raise ImageError("corrupt WebP: its VP8 frame start code is missing")
        width, height = struct.unpack("<HH", body[6:10])
        return width & 0x3FFF, height & 0x3FFF
    if chunk == b"VP8L":
        if body[0] != 0x2F:
            raise ImageError("corrupt WebP: its VP8L signature byte is missing")
        bits = int.from_bytes(body[1:5], "little")
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if chunk == b"VP8X":
        # 4 bytes of flags, then 24-bit canvas width - 1 and height - 1.
        width = int.from_bytes(body[4:7], "little") + 1
        height = int.from_bytes(body[7:10], "little") + 1
        return width, height
    raise ImageError(f"unsupported WebP: unknown first chunk {chunk!r} (expected 'VP8 ', 'VP8L' or 'VP8X')")


# --------------------------------------------------------------------------------------------
# completeness checks (before decoding: OpenCV decodes truncated files into partly grey images)
# --------------------------------------------------------------------------------------------
def check_complete(data: bytes, fmt: str) -> None:
    """Raise ImageError when the encoded image is truncated or its structure is corrupt."""
    if fmt == "png":
        _check_png_complete(data)
    elif fmt == "jpeg":
        _check_jpeg_complete(data)
    elif fmt == "webp":
        _check_webp_complete(data)
    else:
        try:
            _isobmff.check_boxes(data)
        except _isobmff.BoxError as exc:
            raise _box_problem(fmt, exc) from None


def _check_png_complete(data: bytes) -> None:
    pos = 8
    n = len(data)
    seen_idat = False
    while True:
        if pos + 12 > n:
            raise ImageError("truncated PNG: the file ends before its IEND chunk; re-export or re-upload it")
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        kind = data[pos + 4:pos + 8]
        end = pos + 12 + length
        if end > n:
            raise ImageError("truncated PNG: the file ends inside a chunk; re-export or re-upload it")
        (crc,) = struct.unpack(">I", data[end - 4:end])
        if zlib.crc32(data[pos + 4:end - 4]) != crc:
            raise ImageError(f"corrupt PNG: chunk {kind.decode('latin-1', 'replace')!r} fails its CRC check; "
                             "the file is damaged, re-export or re-upload it")
        if kind == b"IDAT":
            seen_idat = True
        elif kind == b"IEND":
            break
        pos = end
    if not seen_idat:
        raise ImageError("corrupt PNG: it has no image data (IDAT chunk)")


def _check_jpeg_complete(data: bytes) -> None:
    # Walk the headers to the first scan (an EXIF thumbnail inside APP1 has its own EOI, which
    # must not count), then require an EOI marker after it. Progressive JPEGs have several
    # scans; the EOI is after the last one.
    sos_payload = None
    for marker, offset, _length in _jpeg_segments(data):
        if marker == 0xDA:
            sos_payload = offset
    if sos_payload is None:  # pragma: no cover - _jpeg_segments raises first
        raise ImageError("corrupt JPEG: no image data (SOS marker)")
    if data.find(b"\xff\xd9", sos_payload) < 0:
        raise ImageError("truncated JPEG: the image data has no end marker (EOI), so the file was cut off; "
                         "re-export or re-upload it")


def _check_webp_complete(data: bytes) -> None:
    (riff_size,) = struct.unpack("<I", data[4:8])
    if len(data) < 8 + riff_size:
        raise ImageError(f"truncated WebP: the header declares {8 + riff_size} bytes but the file has "
                         f"{len(data)}; re-export or re-upload it")


# --------------------------------------------------------------------------------------------
# the public loader
# --------------------------------------------------------------------------------------------
def _read_bytes(source: ImageSource) -> bytes:
    if isinstance(source, (bytes, bytearray, memoryview)):
        return bytes(source)
    if isinstance(source, (str, os.PathLike)):
        path = os.fspath(source)
        if not os.path.exists(path):
            raise ImageError(f"no such image file: {path}")
        if os.path.isdir(path):
            raise ImageError(f"{path} is a folder, not an image file")
        try:
            with open(path, "rb") as fh:
                return fh.read()
        except OSError as exc:
            raise ImageError(f"cannot read the image file {path}: {exc.strerror or exc}") from exc
    read = getattr(source, "read", None)
    if read is None:
        raise TypeError(f"load_image takes a path, bytes or a binary file object, not {type(source).__name__}")
    data = read()
    if isinstance(data, str):
        raise ImageError("the file object was opened in text mode; open the image with 'rb'")
    return bytes(data)


def load_image(source: ImageSource, *, max_pixels: int | None = None) -> np.ndarray:
    """Load a JPEG, PNG, WebP, HEIC/HEIF or AVIF image as an ``(H, W, 3)`` uint8 RGB array.

    Parameters
    ----------
    source : path, bytes or binary file object
        The encoded image. The format is found from the content, never from a file name.
    max_pixels : int, optional
        Refuse images with more than this many pixels (width × height), checked from the
        file header before decoding. Default :data:`DEFAULT_MAX_PIXELS` (100 megapixels).

    Returns
    -------
    numpy.ndarray
        ``(H, W, 3)`` uint8, RGB, rows top to bottom, after applying the orientation (a JPEG's
        EXIF tag, a HEIC's or AVIF's ``irot``/``imir``: a phone photo comes out upright).
        Grayscale and palette images are expanded to three channels; an alpha channel is dropped;
        16-bit PNGs and 10-bit HEIC/AVIF are scaled to 8 bits.

    Raises
    ------
    ImageError
        The input is empty, not one of those formats (the message says what it looks like),
        truncated or corrupt, or has more than ``max_pixels`` pixels.
    """
    data = _read_bytes(source)
    header = read_image_header(data)
    limit = DEFAULT_MAX_PIXELS if max_pixels is None else int(max_pixels)
    if header.pixels > limit:
        raise ImageError(f"the image is {header.width}x{header.height} = {header.pixels / 1e6:.1f} megapixels, "
                         f"more than the limit of {limit / 1e6:g} megapixels; downscale it first")
    check_complete(data, header.format)
    name = _FORMAT_NAMES[header.format]
    image = _DECODERS.get(header.format, _decode_opencv)(data, name)
    if image is None:
        raise ImageError(f"corrupt {name}: its header is readable but the image data cannot "
                         "be decoded; re-export or re-upload it")
    size = image.shape[:2]
    if header.format in ("heif", "avif"):   # a clean aperture ('clap') may crop the coded size
        fits = any(size[0] <= h and size[1] <= w for h, w in ((header.height, header.width),
                                                             (header.width, header.height)))
    else:                                   # EXIF may rotate by 90°
        fits = size in {(header.height, header.width), (header.width, header.height)}
    if not fits:
        raise ImageError(f"corrupt {name}: the header says {header.width}x{header.height} but "
                         f"{image.shape[1]}x{image.shape[0]} pixels were decoded")
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:  # pragma: no cover - every decoder's RGB
        raise ImageError(f"unexpected decoded image layout {image.shape} {image.dtype}")
    return np.ascontiguousarray(image)


def _decode_opencv(data: bytes, name: str) -> np.ndarray | None:
    import cv2

    try:
        return cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR_RGB)
    except cv2.error as exc:  # OpenCV raises for some malformed inputs instead of returning None
        raise ImageError(f"corrupt {name}: the decoder failed ({str(exc).strip()[:120]})") from exc


def _rgb8(image: np.ndarray) -> np.ndarray:
    """Grey or grey + alpha → three channels, RGBA → RGB (uint8 in, uint8 out)."""
    if image.ndim == 2:
        image = image[..., None]
    if image.shape[2] in (2, 4):
        image = image[..., :-1]
    return np.repeat(image, 3, axis=2) if image.shape[2] == 1 else image


def _decode_heif(data: bytes, name: str) -> np.ndarray:
    import pillow_heif

    try:
        # libheif applies irot/imir/clap; 10- and 12-bit HEIC (HDR photos) come out as 8 bits
        heif = pillow_heif.open_heif(data, convert_hdr_to_8bit=True)
        if len(heif) == 0:
            raise ValueError("libheif found no image item it can read")
        image = np.asarray(heif)
    except (ValueError, EOFError, SyntaxError, RuntimeError, OSError) as exc:
        raise ImageError(f"corrupt {name}: the decoder failed ({str(exc).strip()[:160]}); "
                         "re-export or re-upload it") from exc
    if image.dtype != np.uint8:
        raise ImageError(f"unsupported {name}: its pixels decode as {image.dtype} ({heif.mode}); "
                         "save it as an 8- or 10-bit colour image")
    return _rgb8(image)


def _decode_avif(data: bytes, name: str) -> np.ndarray:
    import io

    from PIL import Image, ImageOps, features

    if not features.check("avif"):
        raise ImageError("this installation cannot decode AVIF (its Pillow was built without libavif); "
                         "send a JPEG, PNG, WebP or HEIC file")
    try:
        with Image.open(io.BytesIO(data), formats=["AVIF"]) as im:
            # Pillow reports the AVIF's irot/imir as the EXIF orientation, which exif_transpose applies
            upright = ImageOps.exif_transpose(im)
            image = np.asarray(upright.convert("RGB"))      # an alpha channel is dropped, as for PNG
    except (ValueError, EOFError, SyntaxError, RuntimeError, OSError) as exc:
        raise ImageError(f"corrupt {name}: the decoder failed ({str(exc).strip()[:160]}); "
                         "re-export or re-upload it") from exc
    return _rgb8(image)


_DECODERS = {"heif": _decode_heif, "avif": _decode_avif}


__all__ = ["load_image", "ImageError", "ImageHeader", "read_image_header", "sniff_format", "check_complete",
           "DEFAULT_MAX_PIXELS", "FORMATS_TEXT"]
