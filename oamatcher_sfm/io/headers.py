"""What an image file's header declares, read from its first bytes (no decoding):
the TIFF tags OpenCV's decoder acts on, the bits per sample, which tell the
files whose decoding a change of the reader touches (`io/images.image_digest`),
and the stored size (`io/images.stored_size`).
"""

from __future__ import annotations

import re
import struct

# little- and big-endian TIFF, then BigTIFF
TIFF_MAGIC = (b"II*\0", b"MM\0*", b"II+\0", b"MM\0+")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
PNM_MAGIC = (b"P2", b"P3", b"P5", b"P6")  # the gray and colour kinds (maxval)

TIFF_WIDTH, TIFF_LENGTH = 256, 257
TIFF_BITS_PER_SAMPLE = 258
TIFF_ORIENTATION = 274
_TIFF_SIZES = {3: ("H", 2), 4: ("I", 4)}  # SHORT, LONG: the kinds read here


def tiff_tag(data: bytes, tag: int) -> int | None:
    """The first value of `tag` in a TIFF's first directory (the image OpenCV
    decodes), None when the tag is absent or not SHORT or LONG.

    Raises:
        struct.error: the directory runs past the end of `data`.
    """
    order = "<" if data[:2] == b"II" else ">"
    big = data[2:4] in (b"+\0", b"\0+")
    # BigTIFF: 8-byte offsets, entry counts and value fields
    offset, word, size, field = ("Q", "Q", 20, 8) if big else ("I", "H", 12, 4)
    (ifd,) = struct.unpack_from(order + offset, data, 8 if big else 4)
    (count,) = struct.unpack_from(order + word, data, ifd)
    first = ifd + struct.calcsize(word)
    if first + count * size > len(data):
        raise struct.error(f"a TIFF directory of {count} entries past the end")
    for k in range(count):
        at = first + k * size
        found, kind = struct.unpack_from(order + "HH", data, at)
        if found != tag or kind not in _TIFF_SIZES:
            continue
        fmt, width = _TIFF_SIZES[kind]
        (values,) = struct.unpack_from(order + offset, data, at + 4)  # the count
        value_at = at + size - field  # the value field, left-justified
        if values * width > field:  # stored elsewhere: the field is its offset
            (value_at,) = struct.unpack_from(order + offset, data, value_at)
        return struct.unpack_from(order + fmt, data, value_at)[0]
    return None


def tiff_orientation(data: bytes) -> int:
    """The Orientation tag of a TIFF's first image (the one libtiff hands OpenCV's
    decoder, read from the bytes at hand: COLMAP reads it only from a path, by
    decoding the whole file), 1 when absent, not 1..8 or unreadable."""
    try:
        value = tiff_tag(data, TIFF_ORIENTATION)
    except struct.error:
        return 1
    return value if value is not None and 1 <= value <= 8 else 1


def sample_bits(data: bytes) -> int:
    """The bits per sample a PNG, TIFF or PGM/PPM header declares (the largest
    value's bits for PGM/PPM); 8 for the other formats, which OpenCV decodes to 8
    bits, and 16 for a TIFF whose directory cannot be read (it may be 16-bit)."""
    if data[:8] == PNG_MAGIC and len(data) > 24:
        return data[24]  # IHDR comes first: its bit depth
    if data[:4] in TIFF_MAGIC:
        try:
            bits = tiff_tag(data, TIFF_BITS_PER_SAMPLE)
        except struct.error:
            return 16
        return 1 if bits is None else bits  # the TIFF default: bilevel
    if data[:2] in PNM_MAGIC:
        fields = re.sub(rb"#[^\n]*", b" ", data[:1024]).split()
        if len(fields) > 3 and fields[3].isdigit():
            return int(fields[3]).bit_length()
    return 8


# JPEG start-of-frame markers (0xC4, 0xC8 and 0xCC are other segments)
_JPEG_SOF = set(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def header_size(data: bytes) -> tuple[int, int] | None:
    """(w, h) of the stored pixels a JPEG, PNG, TIFF, BMP, WebP or PGM/PPM header
    declares (`data`: the file's first bytes, all of a TIFF's), None when the
    format is another or its header is not within `data`."""
    try:
        if data[:2] == b"\xff\xd8":
            return _jpeg_size(data)
        if data[:8] == PNG_MAGIC:
            return struct.unpack_from(">II", data, 16)
        if data[:4] in TIFF_MAGIC:
            w, h = tiff_tag(data, TIFF_WIDTH), tiff_tag(data, TIFF_LENGTH)
            return (w, h) if w and h else None
        if data[:2] == b"BM":
            w, h = struct.unpack_from("<ii", data, 18)
            return w, abs(h)  # a negative height: rows stored top-down
        if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
            return _webp_size(data)
        if data[:2] in PNM_MAGIC:
            fields = re.sub(rb"#[^\n]*", b" ", data[:1024]).split()
            return int(fields[1]), int(fields[2])
    except (struct.error, ValueError, IndexError):
        return None
    return None


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    at = 2
    while at + 9 <= len(data):
        if data[at] != 0xFF:
            return None
        marker = data[at + 1]
        if marker == 0xFF:  # fill byte
            at += 1
            continue
        if marker in _JPEG_SOF:
            h, w = struct.unpack_from(">HH", data, at + 5)
            return w, h
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # no length
            at += 2
            continue
        at += 2 + struct.unpack_from(">H", data, at + 2)[0]
    return None


def _webp_size(data: bytes) -> tuple[int, int] | None:
    chunk = data[12:16]
    if chunk == b"VP8 ":  # lossy: 14-bit sides after the key frame's start code
        w, h = struct.unpack_from("<HH", data, 26)
        return w & 0x3FFF, h & 0x3FFF
    if chunk == b"VP8L":  # lossless: 14-bit sides minus one, packed
        (bits,) = struct.unpack_from("<I", data, 21)
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if chunk == b"VP8X":  # extended: 24-bit canvas sides minus one
        w = int.from_bytes(data[24:27], "little") + 1
        return w, int.from_bytes(data[27:30], "little") + 1
    return None
