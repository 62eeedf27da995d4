import os
import struct
import unicodedata

import cv2
import numpy as np
import pycolmap
import pytest
from tiff_file import tiff_with_orientation

from oamatcher_sfm.errors import DataError, DiskFullError, ImageError
from oamatcher_sfm.io.align import read_gray
from oamatcher_sfm.io.geometry import from_colmap, scale_points, to_colmap
from oamatcher_sfm.io.images import (
    read_image,
    read_stored_gray,
    resize_max_side,
    stored_pixels,
    to_gray_float,
    upright_to_raw,
    write_image,
)


def jpeg_with_orientation(image_bgr: np.ndarray, orientation: int) -> bytes:
    ok, enc = cv2.imencode(".jpg", image_bgr, [cv2.IMWRITE_JPEG_QUALITY, 100])
    assert ok
    tiff = b"II*\x00" + struct.pack("<I", 8)
    tiff += struct.pack("<H", 1) + struct.pack("<HHIHH", 0x0112, 3, 1, orientation, 0)
    tiff += struct.pack("<I", 0)
    payload = b"Exif\x00\x00" + tiff
    app1 = b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload
    data = enc.tobytes()
    return data[:2] + app1 + data[2:]


@pytest.mark.parametrize("orientation", range(1, 9))
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_a_tiff_read_as_stored_ignores_its_orientation_tag(
    tmp_path, orientation, dtype
):
    # OpenCV's TIFF decoder turns the pixels by the tag even when told to ignore
    # the orientation: the COLMAP training data was read turned under cameras,
    # depths and poses of the stored frame
    rng = np.random.default_rng(orientation)
    raw = cv2.resize(rng.integers(0, 256, (5, 8, 3), np.uint8), (32, 20))
    samples = raw.astype(dtype) * (16 if dtype == np.uint16 else 1)  # 12-bit
    (tmp_path / "a.tif").write_bytes(tiff_with_orientation(samples, orientation))
    cv2.imwrite(str(tmp_path / "plain.png"), raw[..., ::-1])  # no tag
    bitmap = pycolmap.Bitmap.read(str(tmp_path / "a.tif"), False)
    assert bitmap.exif_orientation() == orientation
    assert (bitmap.width, bitmap.height) == (32, 20)  # COLMAP's stored frame
    stored = read_image(tmp_path / "a.tif", upright=False)
    assert stored.shape == (20, 32, 3)
    assert np.abs(stored.astype(int) - raw).max() <= 1
    gray = read_stored_gray(tmp_path / "a.tif").astype(int)
    assert np.abs(gray - read_stored_gray(tmp_path / "plain.png")).max() <= 1
    up = read_image(tmp_path / "a.tif")  # upright: turned by the tag, as JPEGs
    back = stored_pixels(up, orientation, (32, 20))
    assert np.abs(back.astype(int) - raw).max() <= 1
    if orientation != 1:
        assert up.shape != stored.shape or not np.array_equal(up, stored)


@pytest.mark.parametrize("orientation", [1, 3, 6, 8])
def test_exif_orientation_applied_and_mapped_back(tmp_path, orientation):
    raw = np.zeros((40, 64, 3), np.uint8)
    raw[5:9, 10:14] = 255  # a white square whose centre is raw (11.5, 6.5)
    path = tmp_path / "rot.jpg"
    path.write_bytes(jpeg_with_orientation(raw, orientation))
    assert pycolmap.Bitmap.read(str(path), False).exif_orientation() == orientation
    up = read_image(path)
    assert up.shape[:2] == ((64, 40) if orientation in (6, 8) else (40, 64))
    ys, xs = np.nonzero(to_gray_float(up) > 0.5)
    centre = np.array([[xs.mean(), ys.mean()]])
    back = upright_to_raw(centre, orientation, (64, 40))
    np.testing.assert_allclose(back[0], [11.5, 6.5], atol=0.3)
    stored = to_gray_float(read_image(path, upright=False))  # COLMAP's frame
    ys, xs = np.nonzero(stored > 0.5)
    np.testing.assert_allclose([xs.mean(), ys.mean()], [11.5, 6.5], atol=0.3)


def test_sixteen_bit_gray_and_alpha(tmp_path):
    g16 = np.full((8, 10), 65535, np.uint16)
    cv2.imwrite(str(tmp_path / "a.png"), g16)
    im = read_image(tmp_path / "a.png")
    assert im.shape == (8, 10, 3) and im.dtype == np.uint8 and im.min() == 255
    rgba = np.zeros((8, 10, 4), np.uint8)
    rgba[..., 2] = 200  # red in BGRA
    cv2.imwrite(str(tmp_path / "b.png"), rgba)
    im = read_image(tmp_path / "b.png")
    assert im.shape == (8, 10, 3) and im[0, 0, 0] == 200 and im[0, 0, 2] == 0


@pytest.mark.parametrize("bits", [10, 12, 16])
def test_a_photo_of_fewer_bits_in_a_16_bit_file_fills_the_range(
    tmp_path, shared_data, bits
):
    # scaled by 65535, 12-bit samples were 17 grey levels for matching, and as
    # few for the refinement in the photos (COLMAP's reader): no model was made
    path = shared_data / "strecha" / "fountain-P11" / "images" / "0000.jpg"
    photo = read_image(path)[:200, :300]
    samples = photo.astype(np.int64) * (2**bits - 1) // 255  # 0 .. 2**bits - 1
    cv2.imwrite(str(tmp_path / "a.png"), samples[..., ::-1].astype(np.uint16))
    got = read_image(tmp_path / "a.png")
    assert got.dtype == np.uint8 and photo.max() >= 250
    assert np.abs(got.astype(int) - photo).max() <= 1
    cv2.imwrite(str(tmp_path / "b.png"), photo[..., ::-1])  # as 8-bit
    gray = read_gray(tmp_path / "a.png").astype(int)
    assert np.abs(gray - read_gray(tmp_path / "b.png")).max() <= 1


@pytest.mark.parametrize("orientation", [1, 3, 6, 8])
def test_the_refinement_reads_the_gray_colmap_reads(tmp_path, orientation):
    rng = np.random.default_rng(orientation)
    raw = cv2.resize(rng.integers(0, 255, (10, 16, 3), np.uint8), (64, 40))
    (tmp_path / "a.jpg").write_bytes(jpeg_with_orientation(raw, orientation))
    cv2.imwrite(str(tmp_path / "b.png"), raw)
    for name in ("a.jpg", "b.png"):
        bitmap = pycolmap.Bitmap.read(str(tmp_path / name), False)
        want = bitmap.to_array().reshape(40, 64).astype(int)  # stored frame
        assert np.abs(read_gray(tmp_path / name) - want).max() <= 1


def test_a_float_tiff_is_read_in_0_1_and_refused_beyond(tmp_path):
    # a float TIFF of 0..255 was clipped to a white image: no match, no model
    rng = np.random.default_rng(4)
    pixels = rng.integers(0, 256, (20, 30, 3)).astype(np.float32)
    cv2.imwrite(str(tmp_path / "unit.tif"), pixels / 255)
    assert np.abs(read_image(tmp_path / "unit.tif")[..., ::-1] - pixels).max() <= 1
    cv2.imwrite(str(tmp_path / "a.tif"), pixels)
    with pytest.raises(ImageError, match="float pixels run from 0 to 255") as err:
        read_image(tmp_path / "a.tif")
    assert "a.tif" in str(err.value) and "8- or 16-bit" in str(err.value)
    pixels[0, 0, 0] = np.nan
    cv2.imwrite(str(tmp_path / "b.tif"), pixels / 255)
    with pytest.raises(ImageError, match="b.tif: it has NaN or infinite pixels"):
        read_image(tmp_path / "b.tif")


def test_a_folder_is_named_a_folder(tmp_path):
    # it was "no such file; check the path", of a path that exists
    with pytest.raises(ImageError, match=f"image {tmp_path}: it is a folder"):
        read_image(tmp_path)


def test_a_name_on_disk_in_another_unicode_form_or_case_is_named(tmp_path):
    # a list written on Linux (NFC) of photos copied from macOS (NFD names), or
    # typed on a case-insensitive disk: 'no such file' of a file `ls` shows
    from oamatcher_sfm.sfm.images import inspect_image

    nfc, nfd = (unicodedata.normalize(f, "café.jpg") for f in ("NFC", "NFD"))
    for name in (nfd, "IMG_1.JPG"):
        cv2.imwrite(str(tmp_path / name), np.full((32, 32, 3), 99, np.uint8))
    with pytest.raises(ImageError) as err:
        inspect_image(tmp_path, nfc)
    assert err.value.reason == (
        f"no such file; the folder holds {nfd!r}, the same name in Unicode form "
        "NFD, not NFC: write the name as it is on disk, or rename the file"
    )
    with pytest.raises(ImageError) as err:
        read_image(tmp_path / "img_1.jpg")
    assert err.value.reason == (
        "no such file; the folder holds 'IMG_1.JPG', the same name in another "
        "case: write the name as it is on disk, or rename the file"
    )
    with pytest.raises(ImageError) as err:
        read_image(tmp_path / "other.jpg")
    assert err.value.reason == "no such file; check the path"
    assert inspect_image(tmp_path, nfd).width == 32  # the name as on disk reads


def test_gray_float_of_arrays_of_every_depth_and_channel_count():
    # uint16 was passed on unscaled (values up to 65535: the matcher found next to
    # nothing) and float64 or (H, W, 1) arrays failed inside cv2.cvtColor.
    rgb = np.zeros((2, 3, 3), np.uint8)
    rgb[0, 0] = (255, 0, 0)  # red: 0.299 of white in BT.601 gray
    rgb[1, 2] = (255, 255, 255)
    want = to_gray_float(rgb)
    assert want.dtype == np.float32
    assert want[0, 0] == pytest.approx(0.299, abs=2e-3) and want[1, 2] == 1.0
    for same in (
        rgb.astype(np.uint16) * 257,
        rgb / 255.0,  # float64
        np.dstack([rgb, np.full((2, 3), 255, np.uint8)]),  # RGBA
    ):
        got = to_gray_float(same)
        assert got.dtype == np.float32 and got.shape == (2, 3)
        np.testing.assert_allclose(got, want, atol=2e-3)
    gray = np.array([[0, 32768, 65535]], np.uint16)[..., None]  # (1, 3, 1)
    np.testing.assert_allclose(to_gray_float(gray), [[0, 0.5, 1]], atol=1e-4)
    np.testing.assert_array_equal(to_gray_float(np.eye(2, dtype=bool)), np.eye(2))
    # 12-bit samples in a uint16 array, as a 16-bit file of them reads (they were
    # divided by 65535: 41 matches from the array against 246 from the PNG)
    twelve = np.array([[0, 2048, 4095]], np.uint16)
    np.testing.assert_allclose(to_gray_float(twelve), [[0, 0.5, 1]], atol=1e-3)
    small = np.array([[0, 100, 255]], np.uint16)  # 8 bits used: read as 8-bit
    np.testing.assert_allclose(to_gray_float(small), [[0, 100 / 255, 1]], atol=1e-6)


def test_bad_files_name_the_file(tmp_path):
    (tmp_path / "empty.jpg").write_bytes(b"")
    (tmp_path / "text.jpg").write_text("not an image")
    ok, enc = cv2.imencode(".jpg", np.full((64, 64, 3), 128, np.uint8))
    (tmp_path / "cut.jpg").write_bytes(enc.tobytes()[: len(enc) // 2])
    for name, words in [
        ("missing.jpg", "no such file"),
        ("empty.jpg", "empty"),
        ("text.jpg", "not a readable image"),
        ("cut.jpg", "truncated"),
    ]:
        with pytest.raises(ImageError, match=words) as err:
            read_image(tmp_path / name)
        assert name in str(err.value)


def test_pixel_centre_conventions():
    pts = np.array([[0.0, 0.0], [9.0, 19.0]])
    # Halving a 10x20 image: pixel centre 0 -> 0.5 *0.5 - 0.5 = -0.25.
    np.testing.assert_allclose(scale_points(pts, 0.5), [[-0.25, -0.25], [4.25, 9.25]])
    np.testing.assert_allclose(scale_points(scale_points(pts, 0.5), 2.0), pts)
    np.testing.assert_allclose(from_colmap(to_colmap(pts)), pts)
    assert to_colmap(pts)[0, 0] == 0.5


def test_resize_max_side_never_upscales():
    im = np.zeros((100, 200, 3), np.uint8)
    out, s = resize_max_side(im, 50)
    assert out.shape[:2] == (25, 50) and s == (0.25, 0.25)
    out, s = resize_max_side(im, 500)
    assert out is im and s == (1.0, 1.0)


def test_jpeg_corrupt_in_the_middle_is_refused(tmp_path):
    rng = np.random.default_rng(0)
    noisy = cv2.resize(
        rng.integers(0, 255, (32, 32, 3), np.uint8), (256, 256), cv2.INTER_CUBIC
    )
    ok, enc = cv2.imencode(".jpg", noisy, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    data = bytearray(enc.tobytes())
    mid = len(data) // 2
    for k in range(mid, mid + 64):  # the end marker stays intact
        data[k] ^= 0x5A
    assert data[-2:] == b"\xff\xd9"
    path = tmp_path / "flipped.jpg"
    path.write_bytes(bytes(data))
    with pytest.raises(ImageError, match="flipped.jpg.*corrupt"):
        read_image(path)
    good = tmp_path / "good.jpg"
    good.write_bytes(enc.tobytes())
    assert read_image(good).shape == (256, 256, 3)


def test_write_image_round_trips_and_fails_whole(tmp_path, monkeypatch):
    bgr = np.zeros((6, 9, 3), np.uint8)
    bgr[2, 3] = (10, 20, 30)
    path = write_image(tmp_path / "sub" / "m.png", bgr)
    assert np.array_equal(cv2.imread(str(path)), bgr)  # PNG is lossless
    with pytest.raises(DataError, match="cannot encode .*m.tif2"):
        write_image(tmp_path / "m.tif2", bgr)

    for err, error, text in [
        (OSError(28, "No space left"), DiskFullError, "disk is full: .*m.png could"),
        (OSError(13, "Permission denied"), DataError, "cannot write .*m.png .Perm"),
    ]:

        def no_replace(src, dst, err=err):
            raise err

        with monkeypatch.context() as failing:
            failing.setattr(os, "replace", no_replace)
            with pytest.raises(error, match=text):
                write_image(path, np.full((6, 9, 3), 255, np.uint8))
        assert np.array_equal(cv2.imread(str(path)), bgr)  # the old picture stays
        assert sorted(p.name for p in path.parent.iterdir()) == ["m.png"]


def test_stored_size_reads_headers_and_refuses_what_read_image_refuses(
    tmp_path, monkeypatch
):
    from oamatcher_sfm.io import images

    raw = np.zeros((40, 64, 3), np.uint8)
    (tmp_path / "rot.jpg").write_bytes(jpeg_with_orientation(raw, 6))
    assert images.stored_size(tmp_path / "rot.jpg") == (64, 40)  # COLMAP's frame
    (tmp_path / "a.tif").write_bytes(tiff_with_orientation(raw, 8))
    assert images.stored_size(tmp_path / "a.tif") == (64, 40)
    data = (tmp_path / "rot.jpg").read_bytes()
    (tmp_path / "cut.jpg").write_bytes(data[: len(data) // 2])
    with pytest.raises(ImageError, match="cut.jpg: the JPEG is truncated"):
        images.stored_size(tmp_path / "cut.jpg")
    monkeypatch.setattr(images, "header_size", lambda data: None)  # decoded
    assert images.stored_size(tmp_path / "a.tif") == (64, 40)
    (tmp_path / "text.png").write_text("not an image")
    with pytest.raises(ImageError, match="text.png: not a readable image"):
        images.stored_size(tmp_path / "text.png")
