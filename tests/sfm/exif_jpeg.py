"""Write JPEGs carrying an EXIF orientation (and focal length) tag, for tests.

The APP1 segment is assembled by hand (little-endian TIFF, IFD0 + Exif sub-IFD) so
that the tests need no third-party image or library.
"""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np


def _ifd(entries: list[tuple[int, int, int, bytes]], offset: int, next_ifd: int = 0):
    """Pack one IFD at byte `offset` of the TIFF block; returns (ifd, data) bytes."""
    head = struct.pack("<H", len(entries))
    data_start = offset + 2 + 12 * len(entries) + 4
    body, data = b"", b""
    for tag, typ, count, value in sorted(entries):
        if len(value) <= 4:
            body += struct.pack("<HHI", tag, typ, count) + value.ljust(4, b"\0")
        else:
            body += struct.pack("<HHII", tag, typ, count, data_start + len(data))
            data += value
    return head + body + struct.pack("<I", next_ifd), data


def exif_app1(orientation: int, focal_35mm: int | None = None) -> bytes:
    """The bytes of an APP1 Exif segment with Orientation and FocalLengthIn35mmFilm."""
    ifd0_entries = [(0x0112, 3, 1, struct.pack("<H", orientation))]
    exif_entries = []
    if focal_35mm is not None:
        exif_entries.append((0xA405, 3, 1, struct.pack("<H", focal_35mm)))
        ifd0_entries.append((0x8769, 4, 1, b"\0\0\0\0"))  # patched below
    n0 = len(ifd0_entries)
    exif_offset = 8 + 2 + 12 * n0 + 4
    if exif_entries:
        ifd0_entries[-1] = (0x8769, 4, 1, struct.pack("<I", exif_offset))
    ifd0, data0 = _ifd(ifd0_entries, 8)
    assert not data0
    tiff = b"II*\0" + struct.pack("<I", 8) + ifd0
    if exif_entries:
        sub, data1 = _ifd(exif_entries, exif_offset)
        tiff += sub + data1
    payload = b"Exif\0\0" + tiff
    return b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload


def write_jpeg_with_exif(
    path: Path, raw: np.ndarray, orientation: int, focal_35mm: int | None = None
) -> Path:
    """Encode `raw` (H, W, 3) RGB as stored pixels and insert the Exif segment."""
    ok, buf = cv2.imencode(".jpg", raw[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 98])
    assert ok
    jpg = buf.tobytes()
    assert jpg[:2] == b"\xff\xd8"
    path.write_bytes(jpg[:2] + exif_app1(orientation, focal_35mm) + jpg[2:])
    return path
