"""Safe image loading: content sniffing, a pixel limit checked before decoding, truncation checks.

``load_image`` is what every entry point (command line, HTTP service, worker) uses to turn
untrusted bytes into an ``(H, W, 3)`` uint8 RGB array. It never trusts a file name: the
format is found from the first bytes (magic numbers), the image size is read from the
format's own header (PNG ``IHDR``, JPEG ``SOFn``, WebP ``VP8 ``/``VP8L``/``VP8X``) and compared
with the pixel limit *before* anything is decoded, so a small file declaring a huge image
costs nothing. Truncated files are refused before decoding too (OpenCV would otherwise
return a partly grey picture without complaint): a JPEG must end its entropy-coded data with
an ``EOI`` marker, a PNG must reach its ``IEND`` chunk with every chunk's CRC right, a WebP
must hold as many bytes as its RIFF header declares.

Decoding is OpenCV's (``cv2.imdecode`` with ``IMREAD_COLOR_RGB``), which honours the EXIF
orientation tag of JPEGs, converts grayscale and palette images to three channels and
drops an alpha channel (the colour under transparent pixels is kept as stored).
"""

from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass
from typing import IO, Union

import numpy as np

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

    format: str  # "jpeg" | "png" | "webp"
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
def sniff_format(data: bytes) -> str:
    """Return ``"jpeg"``, ``"png"`` or ``"webp"`` from the magic bytes, or raise ImageError.

    The error message names what the bytes look like instead (HEIC, GIF, text, ...).
    """
    if len(data) == 0:
        raise ImageError("the image is empty (0 bytes): send a JPEG, PNG or WebP file")
    if data[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if data[:8] == _PNG_SIGNATURE:
        return "png"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    raise ImageError(f"not a JPEG, PNG or WebP image: the content looks like {_describe(data)}; "
                     "send a JPEG, PNG or WebP file (the file name does not matter, the content does)")


def _describe(data: bytes) -> str:
    if data[4:8] == b"ftyp":
        brand = data[8:12].decode("latin-1", "replace")
        if brand in ("heic", "heix", "hevc", "heim", "heis", "mif1", "msf1"):
            return "a HEIC/HEIF image (convert it to JPEG first)"
        if brand in ("avif", "avis"):
            return "an AVIF image (convert it to JPEG first)"
        return f"an ISO media file (brand {brand!r})"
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
    else:
        width, height = _webp_size(data)
    if width <= 0 or height <= 0:
        raise ImageError(f"the {fmt.upper()} header declares an empty image ({width}x{height})")
    return ImageHeader(fmt, width, height)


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
    else:
        _check_webp_complete(data)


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
    """Load a JPEG, PNG or WebP image as an ``(H, W, 3)`` uint8 RGB array.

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
        ``(H, W, 3)`` uint8, RGB, rows top to bottom, after applying the EXIF orientation
        (a phone photo comes out upright). Grayscale and palette images are expanded to
        three channels; an alpha channel is dropped; 16-bit PNGs are scaled to 8 bits.

    Raises
    ------
    ImageError
        The input is empty, not a JPEG/PNG/WebP (the message says what it looks like),
        truncated or corrupt, or has more than ``max_pixels`` pixels.
    """
    import cv2

    data = _read_bytes(source)
    header = read_image_header(data)
    limit = DEFAULT_MAX_PIXELS if max_pixels is None else int(max_pixels)
    if header.pixels > limit:
        raise ImageError(f"the image is {header.width}x{header.height} = {header.pixels / 1e6:.1f} megapixels, "
                         f"more than the limit of {limit / 1e6:g} megapixels; downscale it first")
    check_complete(data, header.format)
    buffer = np.frombuffer(data, dtype=np.uint8)
    try:
        image = cv2.imdecode(buffer, cv2.IMREAD_COLOR_RGB)
    except cv2.error as exc:  # OpenCV raises for some malformed inputs instead of returning None
        raise ImageError(f"corrupt {header.format.upper()}: the decoder failed ({str(exc).strip()[:120]})") from exc
    if image is None:
        raise ImageError(f"corrupt {header.format.upper()}: its header is readable but the image data cannot "
                         "be decoded; re-export or re-upload it")
    expected = {(header.height, header.width), (header.width, header.height)}  # EXIF may rotate by 90°
    if image.shape[:2] not in expected:
        raise ImageError(f"corrupt {header.format.upper()}: the header says {header.width}x{header.height} but "
                         f"{image.shape[1]}x{image.shape[0]} pixels were decoded")
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:  # pragma: no cover - IMREAD_COLOR_RGB
        raise ImageError(f"unexpected decoded image layout {image.shape} {image.dtype}")
    return np.ascontiguousarray(image)


__all__ = ["load_image", "ImageError", "ImageHeader", "read_image_header", "sniff_format", "check_complete",
           "DEFAULT_MAX_PIXELS"]
