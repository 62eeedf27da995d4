"""Header facts read from the bytes: they agree with what OpenCV decodes."""

import struct

import cv2
import numpy as np
import pytest
from tiff_file import tiff_with_orientation

from oamatcher_sfm.io.headers import (
    header_size,
    sample_bits,
    tiff_orientation,
    tiff_tag,
)

DEPTH = cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR


@pytest.mark.parametrize("ext", [".png", ".tif", ".pgm", ".jpg", ".webp", ".bmp"])
@pytest.mark.parametrize("top", [255, 4095, 65535])
def test_more_than_8_bits_exactly_when_opencv_decodes_16_bit(ext, top):
    gray = (np.arange(8 * 12).reshape(8, 12) * top // 95).astype(np.uint16)
    ok, data = cv2.imencode(ext, gray if top > 255 else gray.astype(np.uint8))
    assert ok
    decoded = cv2.imdecode(data, DEPTH)
    assert (sample_bits(data.tobytes()) > 8) == (decoded.dtype == np.uint16)


def test_pgm_bits_are_those_of_its_largest_value():
    header = b"P5\n# a comment\n4 2\n4095\n"
    assert sample_bits(header + bytes(16)) == 12
    assert sample_bits(b"P5 4 2 255\n" + bytes(8)) == 8


@pytest.mark.parametrize("dtype, bits", [(np.uint8, 8), (np.uint16, 16)])
def test_tiff_tags_inline_and_stored_after_the_directory(dtype, bits):
    data = tiff_with_orientation(np.zeros((3, 5, 3), dtype), 6)
    assert tiff_orientation(data) == 6  # inline SHORT
    assert tiff_tag(data, 258) == bits  # three SHORTs: stored by offset
    assert (tiff_tag(data, 256), tiff_tag(data, 257)) == (5, 3)  # LONG
    assert tiff_tag(data, 999) is None
    assert sample_bits(data) == bits


def test_a_tiff_of_an_odd_orientation_or_a_cut_directory_reads_upright():
    data = bytearray(tiff_with_orientation(np.zeros((3, 5, 3), np.uint8), 6))
    at = data.index(struct.pack("<HHI", 274, 3, 1))
    data[at + 8 : at + 10] = struct.pack("<H", 9)  # no such orientation
    assert tiff_orientation(bytes(data)) == 1
    assert tiff_orientation(bytes(data[:20])) == 1
    assert sample_bits(bytes(data[:20])) == 16  # unknown: may be 16-bit


@pytest.mark.parametrize(
    ("ext", "params"),
    [
        (".jpg", []),
        (".png", []),
        (".tif", []),
        (".bmp", []),
        (".webp", [cv2.IMWRITE_WEBP_QUALITY, 80]),  # lossy
        (".webp", [cv2.IMWRITE_WEBP_QUALITY, 101]),  # lossless
        (".pgm", []),
        (".ppm", []),
    ],
)
def test_header_sizes_are_the_decoded_sizes(ext, params):
    rng = np.random.default_rng(3)
    for w, h in ((37, 21), (1000, 3)):
        pixels = rng.integers(0, 256, (h, w, 3), np.uint8)
        pixels = pixels[..., 0] if ext == ".pgm" else pixels
        ok, data = cv2.imencode(ext, pixels, params)
        assert ok
        decoded = cv2.imdecode(data, DEPTH)
        assert header_size(data.tobytes()) == (w, h) == decoded.shape[1::-1]


def test_a_header_cut_short_or_of_no_known_format_gives_no_size():
    ok, data = cv2.imencode(".jpg", np.zeros((30, 40, 3), np.uint8))
    assert header_size(data.tobytes()[:20]) is None
    assert header_size(b"GIF89a" + bytes(20)) is None
