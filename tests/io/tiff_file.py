"""Write TIFFs carrying an Orientation tag, for tests (OpenCV writes none; the
directory is assembled by hand so that the tests need no third-party library)."""

from __future__ import annotations

import struct

import numpy as np


def tiff_with_orientation(pixels: np.ndarray, orientation: int) -> bytes:
    """An uncompressed little-endian TIFF of (H, W, 3) RGB uint8 or uint16 pixels
    whose Orientation tag (274) is `orientation`."""
    h, w, _ = pixels.shape
    bits = 8 * pixels.dtype.itemsize
    body = pixels.astype(pixels.dtype.newbyteorder("<")).tobytes()
    tags = [(256, 4, w), (257, 4, h), (258, 3, 0), (259, 3, 1), (262, 3, 2)]
    tags += [(273, 4, 0), (274, 3, orientation), (277, 3, 3), (278, 4, h)]
    tags += [(279, 4, len(body))]
    bits_at = 8 + 2 + 12 * len(tags) + 4  # BitsPerSample's 3 values follow the IFD
    out = b"II*\x00" + struct.pack("<IH", 8, len(tags))
    for tag, kind, value in tags:
        count = 3 if tag == 258 else 1
        value = {258: bits_at, 273: bits_at + 6}.get(tag, value)
        packed = struct.pack("<HH", value, 0) if kind == 3 and count == 1 else None
        packed = packed or struct.pack("<I", value)
        out += struct.pack("<HHI", tag, kind, count) + packed
    return out + struct.pack("<I3H", 0, bits, bits, bits) + body
