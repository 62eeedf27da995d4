"""What an image file's header declares, read from its first bytes (no decoding):
the TIFF tags OpenCV's decoder acts on, and the bits per sample, which tell the
files whose decoding a change of the reader touches (`io/images.image_digest`).
"""

from __future__ import annotations

import re
import struct

# little- and big-endian TIFF, then BigTIFF
TIFF_MAGIC = (b"II*\0", b"MM\0*", b"II+\0", b"MM\0+")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
PNM_MAGIC = (b"P2", b"P3", b"P5", b"P6")  # the gray and colour kinds (maxval)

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
