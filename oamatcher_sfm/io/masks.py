"""User masks: regions no match may start in (sky, people, cars, the photographer).

Files: one PNG per image under a masks folder, named like the image with `.png`
appended (`photos/a.jpg` -> `masks/photos/a.jpg.png`, COLMAP's `mask_path`
naming), in the stored pixel frame and size of the image. Meaning: a nonzero pixel
is ignored. (COLMAP's own masks mean the opposite, black = ignored;
`colmap_masks` writes that form for pycolmap's SIFT.)

On the network's 1/8 grid a cell is ignored when half or more of its pixels
(at the matching resolution) are masked, so no coarse match is seeded there;
`ignored_cells` is the one place this rule lives.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..errors import DataError
from .images import upright_to_raw

CELL = 8
MASKED_FRACTION = 0.5  # a cell with at least this fraction masked is ignored


def mask_path(masks: Path, name: str) -> Path:
    """Where the mask of image `name` (relative to the image root) must be."""
    return Path(masks) / f"{name}.png"


def read_mask(masks: Path, name: str, size: tuple[int, int]) -> np.ndarray:
    """(H, W) bool, True = ignored, of image `name` whose stored size is `size`
    (w, h).

    Raises:
        DataError: the mask is missing (with the likely misnamed file, if any),
            unreadable, of another size than the image, or ignores every pixel.
    """
    path = mask_path(masks, name)
    if not path.is_file():
        stem = Path(masks) / Path(name).with_suffix(".png")
        hint = f" (found {stem}: name it {path.name})" if stem.is_file() else ""
        raise DataError(
            f"no mask for image {name}: expected {path}{hint}; masks are named "
            "after the image with .png appended, nonzero = ignore"
        )
    mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if mask is None:
        raise DataError(f"mask {path} of image {name} is not a readable PNG")
    if (mask.shape[1], mask.shape[0]) != tuple(size):
        raise DataError(
            f"mask {path} is {mask.shape[1]}x{mask.shape[0]} but image {name} is "
            f"{size[0]}x{size[1]}; give a mask of the stored image's size"
        )
    ignore = ignored_pixels(mask)
    if ignore.all():
        # an image no match may start in: most likely a mask of COLMAP's convention
        # (white = keep), which left in would drop the image from the model unsaid
        raise DataError(
            f"mask {path} of image {name} ignores every pixel (here nonzero = "
            "ignore, the opposite of COLMAP's black = ignore); invert it (255 - "
            "mask) or leave the image out with --image-list"
        )
    return ignore


def ignored_pixels(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool, True = ignored, of a mask of (H, W) or (H, W, C) values: the
    pixels nonzero in any channel (a mask PNG read as colour has three)."""
    return (mask.reshape(mask.shape[0], mask.shape[1], -1) != 0).any(axis=2)


def to_upright(mask: np.ndarray, orientation: int) -> np.ndarray:
    """A stored-frame mask in the upright frame `read_image` gives (EXIF applied)."""
    if orientation == 1:
        return mask
    h, w = mask.shape
    uw, uh = (w, h) if orientation <= 4 else (h, w)
    ys, xs = np.mgrid[0:uh, 0:uw]
    up = np.stack([xs.ravel(), ys.ravel()], 1)
    raw = upright_to_raw(up, orientation, (w, h)).astype(np.int64)
    return mask[raw[:, 1], raw[:, 0]].reshape(uh, uw)


def ignored_cells(
    ignore: np.ndarray, resized: tuple[int, int], grid: tuple[int, int]
) -> np.ndarray:
    """(gh, gw) bool, True = ignored: cells of the padded 1/8 `grid` with at least
    `MASKED_FRACTION` of their pixels masked. `ignore` (H, W) is in the frame of the
    image given to the matcher, `resized` (h, w) its size at the matching resolution.
    """
    h, w = resized
    gh, gw = grid
    frac = cv2.resize(ignore.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    padded = np.zeros((gh * CELL, gw * CELL), np.float32)
    padded[:h, :w] = frac[: gh * CELL, : gw * CELL]
    cells = padded.reshape(gh, CELL, gw, CELL).mean(axis=(1, 3))
    return cells >= MASKED_FRACTION


def colmap_masks(masks: Path, names: list[str], sizes: dict, out: Path) -> Path:
    """COLMAP-convention copies (0 = ignore, 255 = keep) of the masks of `names`."""
    for name in names:
        keep = np.where(read_mask(masks, name, sizes[name]), 0, 255).astype(np.uint8)
        path = mask_path(out, name)
        path.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(path), keep):
            raise DataError(f"cannot write {path}; check that its folder is writable")
    return Path(out)


def masks_signature(masks: Path | None, names: list[str]) -> str:
    """Names the masks folder and its files' sizes and times (for match caches)."""
    if masks is None:
        return ""
    parts = []
    for name in sorted(names):
        path = mask_path(masks, name)
        stat = path.stat() if path.is_file() else None
        parts.append(f"{name}:{stat.st_size}:{stat.st_mtime_ns}" if stat else name)
    digest = hash_text("|".join(parts))
    return f" masks={Path(masks).resolve()}:{digest}"


def hash_text(text: str) -> str:
    import hashlib

    return hashlib.sha256(text.encode()).hexdigest()[:16]


def read_upright_mask(
    masks: Path, name: str, size: tuple[int, int], orientation: int
) -> np.ndarray:
    """`read_mask` turned into the upright frame matching runs in."""
    return to_upright(read_mask(masks, name, size), orientation)
