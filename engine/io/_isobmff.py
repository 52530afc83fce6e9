"""The few ISO base media file format (ISO/IEC 14496-12) structures a HEIF or AVIF photo is checked with.

HEIC (an iPhone's default) and AVIF are HEIF files: a ``ftyp`` box naming the brand, a ``meta`` box that
describes the items (the primary image, a grid of tiles, the EXIF block) and an ``mdat`` box with the
coded data. Before anything is decoded, facefit reads from them with a few lines of its own, as it does
for PNG, JPEG and WebP headers:

* the brand (:func:`brand`): HEIF (HEVC-coded, ``heic`` …) or AVIF (AV1-coded);
* completeness (:func:`check_boxes`): every top-level box must fit in the file (libheif decodes a cut-off
  ``mdat`` into a picture without complaint, as libjpeg does);
* the declared size (:func:`primary_size`): the primary item's ``ispe`` property, before ``irot``/``clap``
  (so the pixel limit is checked on an upper bound of what the decoder makes);
* the EXIF block (:func:`exif_tiff`): the item of type ``Exif`` located through ``iinf``/``iloc``.
"""

from __future__ import annotations

import struct

#: major or compatible brands of AV1-coded HEIF (AVIF)
AVIF_BRANDS = frozenset({"avif", "avis"})
#: brands of HEVC-coded (and generic) HEIF: ``mif1``/``msf1`` alone are HEIF image/sequence files
HEIF_BRANDS = frozenset({"heic", "heix", "heim", "heis", "hevc", "hevx", "hevm", "hevs", "mif1", "msf1"})


class BoxError(ValueError):
    """The box structure is cut short or inconsistent; the message says which box."""


def brands(data: bytes) -> list[str]:
    """The ``ftyp`` box's major brand followed by its compatible brands (``[]`` without a ``ftyp``)."""
    if len(data) < 12 or data[4:8] != b"ftyp":
        return []
    (size,) = struct.unpack(">I", data[:4])
    end = min(max(size, 16), len(data))
    found = [data[8:12]] + [data[p:p + 4] for p in range(16, end - 3, 4)]
    return [b.decode("latin-1") for b in found]


def brand(data: bytes) -> str | None:
    """``"avif"``, ``"heif"`` or None (not a HEIF image file) from the ``ftyp`` box."""
    found = set(brands(data))
    if found & AVIF_BRANDS:
        return "avif"
    if found & HEIF_BRANDS:
        return "heif"
    return None


def _boxes(data: bytes, start: int, end: int):
    """Yield ``(type, payload start, box end)`` for the boxes between ``start`` and ``end``."""
    pos = start
    while pos < end:
        if pos + 8 > end:
            raise BoxError(f"the file ends inside a box header at byte {pos}")
        size, kind = struct.unpack(">I4s", data[pos:pos + 8])
        header = 8
        if size == 1:           # a 64-bit size follows the type
            if pos + 16 > end:
                raise BoxError(f"the file ends inside the header of its {kind.decode('latin-1')!r} box")
            (size,) = struct.unpack(">Q", data[pos + 8:pos + 16])
            header = 16
        elif size == 0:         # the box runs to the end of its container
            size = end - pos
        name = kind.decode("latin-1", "replace")
        if size < header:
            raise BoxError(f"its {name!r} box declares an impossible size of {size} bytes")
        if pos + size > end:
            raise BoxError(f"the file ends inside its {name!r} box (declared {size} bytes from byte {pos}, "
                           f"{end - pos} there)")
        yield name, pos + header, pos + size
        pos += size


def check_boxes(data: bytes) -> None:
    """Raise :class:`BoxError` when a top-level box reaches past the end of the file (a truncated file)."""
    for _ in _boxes(data, 0, len(data)):
        pass


def _child(data: bytes, start: int, end: int, name: str) -> tuple[int, int] | None:
    for kind, payload, box_end in _boxes(data, start, end):
        if kind == name:
            return payload, box_end
    return None


def _meta(data: bytes) -> tuple[int, int]:
    found = _child(data, 0, len(data), "meta")
    if found is None:
        raise BoxError("it has no 'meta' box (the description of its images)")
    return found[0] + 4, found[1]          # a full box: version and flags first


def _uint(data: bytes, pos: int, size: int) -> int:
    if size == 0:
        return 0
    if pos + size > len(data):
        raise BoxError("a box ends before its fields")
    return int.from_bytes(data[pos:pos + size], "big")


def _primary_item(data: bytes, start: int, end: int) -> int:
    pitm = _child(data, start, end, "pitm")
    if pitm is None:
        raise BoxError("its 'meta' box names no primary image ('pitm')")
    version = data[pitm[0]]
    return _uint(data, pitm[0] + 4, 2 if version == 0 else 4)


def primary_size(data: bytes) -> tuple[int, int]:
    """``(width, height)`` of the primary image's ``ispe`` property: the coded size, before any rotation or crop."""
    start, end = _meta(data)
    item = _primary_item(data, start, end)
    iprp = _child(data, start, end, "iprp")
    if iprp is None:
        raise BoxError("its 'meta' box has no item properties ('iprp')")
    ipco = _child(data, iprp[0], iprp[1], "ipco")
    if ipco is None:
        raise BoxError("its item properties have no 'ipco' box")
    properties = list(_boxes(data, ipco[0], ipco[1]))
    for kind, payload, box_end in _boxes(data, iprp[0], iprp[1]):
        if kind != "ipma":
            continue
        version, flags = data[payload], _uint(data, payload + 1, 3)
        pos = payload + 4
        count = _uint(data, pos, 4)
        pos += 4
        for _ in range(count):
            item_id = _uint(data, pos, 2 if version < 1 else 4)
            pos += 2 if version < 1 else 4
            n = _uint(data, pos, 1)
            pos += 1
            wide = flags & 1
            for _ in range(n):
                index = _uint(data, pos, 2 if wide else 1) & (0x7FFF if wide else 0x7F)
                pos += 2 if wide else 1
                if item_id == item and 1 <= index <= len(properties) and properties[index - 1][0] == "ispe":
                    at = properties[index - 1][1]
                    return _uint(data, at + 4, 4), _uint(data, at + 8, 4)
            if pos > box_end:
                raise BoxError("its 'ipma' box is shorter than its entries")
    raise BoxError("its primary image has no size property ('ispe')")


def _item_of_type(data: bytes, start: int, end: int, item_type: bytes) -> int | None:
    iinf = _child(data, start, end, "iinf")
    if iinf is None:
        return None
    version = data[iinf[0]]
    first = iinf[0] + 4 + (2 if version == 0 else 4)
    for kind, payload, _ in _boxes(data, first, iinf[1]):
        if kind != "infe" or data[payload] < 2:
            continue
        wide = data[payload] >= 3
        item_id = _uint(data, payload + 4, 4 if wide else 2)
        at = payload + 4 + (4 if wide else 2) + 2          # item id, protection index
        if data[at:at + 4] == item_type:
            return item_id
    return None


def _item_extents(data: bytes, start: int, end: int, wanted: int) -> list[tuple[int, int]] | None:
    """The file extents ``[(offset, length)]`` of item ``wanted`` from ``iloc`` (None: not stored in the file)."""
    iloc = _child(data, start, end, "iloc")
    if iloc is None:
        return None
    pos = iloc[0]
    version = data[pos]
    sizes = _uint(data, pos + 4, 2)
    offset_size, length_size, base_size = sizes >> 12, (sizes >> 8) & 15, (sizes >> 4) & 15
    index_size = sizes & 15 if version in (1, 2) else 0
    pos += 6
    count = _uint(data, pos, 2 if version < 2 else 4)
    pos += 2 if version < 2 else 4
    for _ in range(count):
        item_id = _uint(data, pos, 2 if version < 2 else 4)
        pos += 2 if version < 2 else 4
        method = 0
        if version in (1, 2):
            method = _uint(data, pos, 2) & 15
            pos += 2
        pos += 2                                           # data reference index
        base = _uint(data, pos, base_size)
        pos += base_size
        n = _uint(data, pos, 2)
        pos += 2
        extents = []
        for _ in range(n):
            pos += index_size
            extents.append((base + _uint(data, pos, offset_size), _uint(data, pos + offset_size, length_size)))
            pos += offset_size + length_size
        if item_id == wanted:
            return extents if method == 0 else None        # 1 (idat) and 2 (item) are not used for EXIF
    return None


def exif_tiff(data: bytes) -> bytes | None:
    """The TIFF structure of the file's EXIF item (``II*`` or ``MM*`` first), or None without one.

    The item holds a 4-byte offset to the TIFF header, then the header (some writers put ``Exif\\0\\0``
    between them, which the offset skips).
    """
    try:
        start, end = _meta(data)
        item = _item_of_type(data, start, end, b"Exif")
        if item is None:
            return None
        extents = _item_extents(data, start, end, item)
        if not extents:
            return None
        payload = b"".join(data[o:o + n] for o, n in extents)
        skip = _uint(payload, 0, 4)
        tiff = payload[4 + skip:]
        if tiff[:6] == b"Exif\x00\x00":
            tiff = tiff[6:]
        return tiff if tiff[:2] in (b"II", b"MM") else None
    except (BoxError, IndexError):
        return None


__all__ = ["brand", "brands", "check_boxes", "primary_size", "exif_tiff", "BoxError", "AVIF_BRANDS", "HEIF_BRANDS"]
