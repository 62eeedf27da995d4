"""Reading images the one way used for matching and for the COLMAP database.

`read_image` returns the *upright* image: EXIF orientation applied, 16-bit
scaled to 8-bit (by the bits its samples use: 12-bit data in a 16-bit file fills
the range), grayscale expanded to RGB, alpha dropped. With the EXIF
orientation (`pycolmap.Bitmap.exif_orientation`), `upright_to_raw` moves keypoints
into the stored (raw) pixel frame when callers need it.
"""

from __future__ import annotations

import functools
import hashlib
import os
import unicodedata
from pathlib import Path

import cv2
import numpy as np

from ..errors import DataError, ImageError
from .headers import TIFF_MAGIC, header_size, sample_bits, tiff_orientation
from .lists import write_bytes
from .stderr import with_stderr

IMAGE_EXTENSIONS = tuple(".jpg .jpeg .png .bmp .tif .tiff .webp .pgm .ppm".split())
FLOAT_SLACK = 1e-3  # float pixels a writer's rounding put just outside [0, 1]


def is_image_file(path: Path) -> bool:
    """True when the file name has an image extension we read."""
    return path.suffix.lower() in IMAGE_EXTENSIONS


def _check_complete(path: Path, data: bytes) -> None:
    # libjpeg/libpng decode truncated files into partly grey images with only a
    # warning; look for the end markers so such files are reported, not used.
    head = data[:8]
    if head[:2] == b"\xff\xd8" and b"\xff\xd9" not in data[-4096:]:
        raise ImageError(path, "the JPEG is truncated (no end marker); re-copy it")
    if head == b"\x89PNG\r\n\x1a\n" and b"IEND" not in data[-64:]:
        raise ImageError(path, "the PNG is truncated (no IEND chunk); re-copy it")


def read_image(path: str | Path, upright: bool = True) -> np.ndarray:
    """Read an image file as upright (H, W, 3) uint8 RGB; with ``upright`` False,
    as stored (EXIF orientation not applied: COLMAP's pixel frame).

    Raises `ImageError` naming the file when it is missing, empty, truncated,
    corrupt or not an image.
    """
    path = check_image_file(path)
    return decode_image(path.read_bytes(), path, upright)


def check_image_file(path: str | Path) -> Path:
    """`path`, a file that exists (its contents are read by `read_image`).

    Raises:
        ImageError: `path` is missing or a folder.
    """
    path = Path(path)
    if path.is_dir():
        raise ImageError(path, "it is a folder; give the path of an image file")
    if not path.is_file():
        raise ImageError(path, f"no such file; {_missing_hint(path)}")
    return path


def _missing_hint(path: Path) -> str:
    """What to check for the missing `path`: the file of its folder whose name
    differs only in Unicode form (NFC / NFD: macOS writes decomposed names) or
    in case, where there is one; lists and models name it as written."""
    near = _folder_keys(path.parent).get(_name_key(path.name))
    if near is None:
        return "check the path"
    if unicodedata.normalize("NFC", near) == unicodedata.normalize("NFC", path.name):
        how = f"in Unicode form {_form(near)}, not {_form(path.name)}"
    else:
        how = "in another case"
    return (
        f"the folder holds {near!r}, the same name {how}: write the name as it "
        "is on disk, or rename the file"
    )


def _form(name: str) -> str:
    """NFC (composed), NFD (decomposed: as macOS writes names) or mixed."""
    for form in ("NFC", "NFD"):
        if unicodedata.is_normalized(form, name):
            return form
    return "mixed"


def _name_key(name: str) -> str:
    return unicodedata.normalize("NFC", name).casefold()


def _folder_keys(folder: Path) -> dict[str, str]:
    """`_name_key` -> name of the files in `folder` (none when it is not one)."""
    try:
        stamp = folder.stat().st_mtime_ns
    except OSError:
        return {}
    return _listed_keys(str(folder), stamp)


@functools.lru_cache(maxsize=8)
def _listed_keys(folder: str, stamp: int) -> dict[str, str]:
    # keyed on the folder's mtime: a file added or removed lists it again
    try:
        names = sorted(os.listdir(folder))
    except OSError:
        return {}
    return {_name_key(n): n for n in reversed(names)}


HEADER_BYTES = 1 << 18  # a JPEG's SOF follows its EXIF (at most 64 KiB) and ICC
TAIL_BYTES = 4096  # the end markers `_check_complete` looks for


def stored_size(path: str | Path) -> tuple[int, int]:
    """(w, h) of the stored pixels of the image file at `path` (EXIF orientation
    not applied: the size COLMAP's camera of it has), from its header and the
    end of the file; decoded only when its header is not one `header_size` reads.

    Raises:
        ImageError: as `read_image` for a missing, empty or truncated file, or a
            header that is not an image's.
    """
    path = check_image_file(path)
    with open(path, "rb") as f:
        data = f.read(HEADER_BYTES)
        if data[:4] in TIFF_MAGIC:  # its directory may be anywhere
            data += f.read()
        end = f.seek(0, os.SEEK_END)
        if end > len(data):
            f.seek(max(len(data), end - TAIL_BYTES))
            data += f.read()
    if not data:
        raise ImageError(path, "the file is empty; remove or replace it")
    _check_complete(path, data)
    size = header_size(data)
    if size is None or min(size) <= 0:
        return decode_image(path.read_bytes(), path, upright=False).shape[1::-1]
    return int(size[0]), int(size[1])


def is_deep(path: str | Path) -> bool:
    """Whether the image file at `path` declares more than 8 bits per sample
    (`headers.sample_bits` of its header, all of a TIFF): the files COLMAP's
    reader cuts to their high byte (12-bit data in a 16-bit file nearly black),
    which `read_image` scales by the bits their samples use."""
    with open(path, "rb") as f:
        data = f.read(HEADER_BYTES)
        if data[:4] in TIFF_MAGIC:  # its directory may be anywhere
            data += f.read()
    return sample_bits(data) > 8


def decode_image(data: bytes, path: str | Path, upright: bool = True) -> np.ndarray:
    """`read_image` of bytes already read from `path` (named in the errors); with
    `upright` False, the stored pixels (EXIF or TIFF orientation not applied)."""
    path = Path(path)
    if not data:
        raise ImageError(path, "the file is empty; remove or replace it")
    _check_complete(path, data)
    buf = np.frombuffer(data, dtype=np.uint8)
    # ANYDEPTH keeps 16-bit, ANYCOLOR keeps gray/colour; EXIF orientation is
    # applied unless IGNORE_ORIENTATION is set.
    flags = cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR
    flags |= 0 if upright else cv2.IMREAD_IGNORE_ORIENTATION
    if data[:2] == b"\xff\xd8":
        # libjpeg reports damaged entropy-coded data only as a warning on stderr
        # and still returns an image, grey or garbled below the damage.
        image, warnings = with_stderr(lambda: cv2.imdecode(buf, flags))
        if "Corrupt JPEG data" in warnings:
            raise ImageError(
                path, "the JPEG is corrupt (libjpeg: Corrupt JPEG data); re-copy it"
            )
        if warnings:
            os.write(2, warnings.encode())
    else:
        image = cv2.imdecode(buf, flags)
    if image is None:
        raise ImageError(path, "not a readable image (corrupt or unknown format)")
    if image.dtype.kind == "f":
        _check_float_range(path, image)
    rgb = _to_rgb8(image)
    if not upright and data[:4] in TIFF_MAGIC:
        # OpenCV's TIFF decoder turns the pixels by the tag whatever the flags
        orientation = tiff_orientation(data)
        raw = rgb.shape[1::-1] if orientation <= 4 else rgb.shape[:2]
        rgb = stored_pixels(rgb, orientation, raw)
    return rgb


def _check_float_range(path: Path, image: np.ndarray) -> None:
    """Refuse float pixels (a float TIFF) that are not in [0, 1], the range both
    our reader and COLMAP's map to black..white: 0..255 floats would be white."""
    if not np.isfinite(image).all():
        raise ImageError(
            path, "it has NaN or infinite pixels; save it as an 8- or 16-bit image"
        )
    low, high = float(image.min()), float(image.max())
    if low < -FLOAT_SLACK or high > 1 + FLOAT_SLACK:
        raise ImageError(
            path,
            f"its float pixels run from {low:g} to {high:g}, but floats are read "
            "as 0 (black) to 1 (white); save it as an 8- or 16-bit image, or "
            "scaled to 0..1",
        )


# COLMAP's gray (`pycolmap.Bitmap.read(path, False)`): Rec. 709 luma, rounded
REC709_LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)


def read_stored_gray(path: str | Path) -> np.ndarray:
    """The stored pixels (EXIF orientation not applied) as COLMAP's gray, uint8
    (H, W), with 16-bit files scaled as `read_image` scales them (COLMAP's reader
    leaves 12-bit samples in a 16-bit file as a few dark grey levels).

    Raises:
        ImageError: as `read_image`.
    """
    rgb = read_image(path, upright=False)
    return np.rint(rgb.astype(np.float32) @ REC709_LUMA).astype(np.uint8)


def file_digest(path: str | Path) -> str:
    """The sha256 of the file's bytes (of a checkpoint, a scene file)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# The readings of files that changed since caches of matches were first kept,
# named after the sha256 of the files they change (found by their headers), so
# that those files' cached matches are made again and no other's: 16-bit samples
# were scaled by 65535 (12-bit data was 17 grey levels), now by the bits they use.
READ_16_BIT = "read=16-bit-by-bits-used"


def image_digest(data: bytes) -> str:
    """What caches of matches key an image file of bytes `data` on: its sha256,
    followed by the reading of its pixels for files of more than 8 bits per
    sample (`READ_16_BIT`)."""
    digest = hashlib.sha256(data).hexdigest()
    return f"{digest} {READ_16_BIT}" if sample_bits(data) > 8 else digest


def image_file_digest(path: str | Path) -> str:
    """`image_digest` of the file at `path`."""
    return image_digest(Path(path).read_bytes())


def write_image(path: str | Path, bgr: np.ndarray) -> Path:
    """Write a BGR uint8 image in the format its suffix names (PNG, JPEG), whole
    or not at all (`io/lists.write_bytes`), creating the folder.

    Raises:
        DataError: the suffix is not an image format, or the file cannot be
            written.
    """
    path = Path(path)
    try:
        ok, data = cv2.imencode(path.suffix or ".png", bgr)
    except cv2.error:
        ok = False
    if not ok:
        raise DataError(f"cannot encode {path}; give a .png or .jpg file name")
    try:
        write_bytes(path, data.tobytes())
    except OSError as err:
        raise DataError(
            f"cannot write {path} ({err.strerror}); check that its folder is writable"
        ) from err
    return path


def _sample_range(image: np.ndarray) -> int:
    """The largest value of the bits a 16-bit image's samples use (8 at least).

    Cameras write 10- or 12-bit samples into 16-bit PNG and TIFF unscaled, and the
    files rarely say so (OpenCV ignores PNG's sBIT): scaled by 65535 such an image
    would be a few grey levels, dark and banded.
    """
    bits = max(8, int(image.max()).bit_length())
    return 2**bits - 1


def _to_rgb8(image: np.ndarray) -> np.ndarray:
    if image.dtype == np.uint16:
        scale = 255.0 / _sample_range(image)
        image = (image.astype(np.float32) * scale + 0.5).astype(np.uint8)
    elif image.dtype in (np.float32, np.float64):
        image = (np.clip(image, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    elif image.dtype != np.uint8:
        image = cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def to_gray_float(image: np.ndarray) -> np.ndarray:
    """(H, W, 3 or 4) RGB[A] or (H, W[, 1]) gray, uint8, uint16 or float in [0, 1]
    -> (H, W) float32 in [0, 1]; uint16 scaled by the bits its samples use, as
    `read_image` scales a 16-bit file (`_sample_range`)."""
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if image.dtype == np.uint16:
        image = image.astype(np.float32) / float(_sample_range(image))
    elif image.dtype != np.uint8:
        image = image.astype(np.float32)  # cvtColor takes no float64 or bool
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    if image.dtype == np.uint8:
        return image.astype(np.float32) / 255.0
    return image


def resize_max_side(
    image: np.ndarray, max_side: int | None
) -> tuple[np.ndarray, tuple[float, float]]:
    """Downscale so the longer side is at most ``max_side`` (never upscale).

    Returns the image and the scale (sx, sy) = new / old for `scale_points`.
    """
    h, w = image.shape[:2]
    nw, nh = matched_size((w, h), max_side)
    if (nw, nh) == (w, h):
        return image, (1.0, 1.0)
    out = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
    return out, (nw / w, nh / h)


def matched_size(size: tuple[int, int], max_side: int | None) -> tuple[int, int]:
    """(w, h) of an image of `size` (w, h) after `resize_max_side`."""
    w, h = size
    if max_side is None or max(h, w) <= max_side:
        return w, h
    s = max_side / max(h, w)
    return max(1, round(w * s)), max(1, round(h * s))


def shrink(image: np.ndarray, factor: float) -> tuple[np.ndarray, tuple[float, float]]:
    """``image`` resized by ``factor`` <= 1 (area interpolation, sides at least 8
    pixels) and the scale (sx, sy) = new / old; as given for 1."""
    if factor >= 1.0:
        return image, (1.0, 1.0)
    h, w = image.shape[:2]
    nw, nh = max(8, round(w * factor)), max(8, round(h * factor))
    out = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
    return out, (nw / w, nh / h)


def upright_to_raw(
    points: np.ndarray, orientation: int, raw_size: tuple[int, int]
) -> np.ndarray:
    """Map (N, 2) points of the upright image back into the stored pixel frame.

    ``raw_size`` is (width, height) of the image as stored in the file.
    Orientation values follow the EXIF standard (1 = upright already).
    """
    w, h = raw_size
    x, y = points[:, 0], points[:, 1]
    # For each orientation, where the upright pixel (x, y) sits in the raw frame.
    table = {
        1: (x, y),
        2: (w - 1 - x, y),
        3: (w - 1 - x, h - 1 - y),
        4: (x, h - 1 - y),
        5: (y, x),
        6: (y, h - 1 - x),
        7: (w - 1 - y, h - 1 - x),
        8: (w - 1 - y, x),
    }
    rx, ry = table.get(orientation, (x, y))
    return np.stack([rx, ry], axis=1).astype(points.dtype, copy=False)


def stored_pixels(
    image: np.ndarray, orientation: int, raw_size: tuple[int, int]
) -> np.ndarray:
    """The stored-frame pixels of an upright image (EXIF orientation undone):
    the pixel at upright (x, y) goes to `upright_to_raw`'s (x, y)."""
    # 5..8 hold the upright image transposed: raw (y, x) from upright (x, y)
    turned = image.swapaxes(0, 1) if orientation in (5, 6, 7, 8) else image
    flips = {2: (1,), 3: (0, 1), 4: (0,), 6: (0,), 7: (0, 1), 8: (1,)}
    out = np.flip(turned, flips.get(orientation, ()))
    if out.shape[1::-1] != tuple(raw_size):
        raise ValueError(f"an image of stored size {raw_size} cannot be {image.shape}")
    return np.ascontiguousarray(out)
