"""Pixel-frame conventions, defined once (see DESIGN.md).

Inside the project the centre of the top-left pixel is (0, 0) (OpenCV / hloc).
COLMAP puts the top-left *corner* at (0, 0); `to_colmap` / `from_colmap` are the
only places that shift by half a pixel.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np


@dataclass(frozen=True)
class ImagePoints:
    """Points (M, 2) in one image, in its pixels: the image is what the consumer
    reads (an RGB or gray array, or `io.align.Pyramid` of one)."""

    image: Any
    points: np.ndarray


def scale_points(points: np.ndarray, scale: tuple[float, float] | float) -> np.ndarray:
    """Map (N, 2) points from an image into the same image resized by ``scale``.

    ``scale`` is (sx, sy) = new_size / old_size per axis. Pixel centres are
    mapped onto pixel centres: x_new = (x_old + 0.5) * sx - 0.5.
    """
    s = np.broadcast_to(np.asarray(scale, dtype=np.float64), (2,))
    pts = np.asarray(points, dtype=np.float64)
    return ((pts + 0.5) * s - 0.5).astype(np.asarray(points).dtype, copy=False)


def to_colmap(points: np.ndarray) -> np.ndarray:
    """Project convention (pixel centre at 0) to COLMAP's (pixel corner at 0)."""
    return np.asarray(points) + 0.5


def from_colmap(points: np.ndarray) -> np.ndarray:
    """COLMAP convention (pixel corner at 0) to the project's (pixel centre at 0)."""
    return np.asarray(points) - 0.5


def f_inliers(k0: np.ndarray, k1: np.ndarray, threshold: float) -> int:
    """Inliers of a fundamental-matrix RANSAC of the matches k0 <-> k1 (M, 2) at
    ``threshold`` pixels, seeded (0 with fewer than 8 matches): how the turn and
    scale searches compare their tries."""
    if len(k0) < 8:
        return 0
    cv2.setRNGSeed(0)
    x0, x1 = np.asarray(k0, np.float64), np.asarray(k1, np.float64)
    _, mask = cv2.findFundamentalMat(x0, x1, cv2.FM_RANSAC, threshold, 0.999, 2000)
    return 0 if mask is None else int(mask.sum())


def turn(image: np.ndarray, k: int) -> np.ndarray:
    """`image` turned clockwise by k quarter turns."""
    return np.ascontiguousarray(np.rot90(image, -k))


def unturn_points(points: np.ndarray, k: int, size: tuple[int, int]) -> np.ndarray:
    """(N, 2) points of `turn(image, k)` in the frame of `image`, whose (w, h) is
    `size`; pixel centres at integer coordinates (DESIGN.md)."""
    w, h = size
    x, y = points[:, 0], points[:, 1]
    k %= 4
    if k == 0:
        return points.copy()
    if k == 1:  # clockwise: (x, y) -> (h - 1 - y, x)
        back = (y, h - 1 - x)
    elif k == 2:
        back = (w - 1 - x, h - 1 - y)
    else:  # counter-clockwise: (x, y) -> (y, w - 1 - x)
        back = (w - 1 - y, x)
    return np.stack(back, axis=1).astype(points.dtype, copy=False)


def fit_homography(
    k0: np.ndarray, k1: np.ndarray, threshold: float, min_inliers: int
) -> np.ndarray | None:
    """The homography k0 -> k1 that MAGSAC++ fits at ``threshold`` pixels of image 1
    (OpenCV's USAC, its own fixed seed); None with fewer than ``min_inliers``
    inliers, or when it is not finite and invertible."""
    if len(k0) < max(4, min_inliers):
        return None
    x0, x1 = np.asarray(k0, np.float64), np.asarray(k1, np.float64)
    H, mask = cv2.findHomography(
        x0, x1, cv2.USAC_MAGSAC, threshold, maxIters=10000, confidence=0.9999
    )
    if H is None or mask is None or int(mask.sum()) < min_inliers:
        return None
    if not np.isfinite(H).all() or abs(np.linalg.det(H)) < 1e-12:
        return None
    return H


def warp_image(
    image: np.ndarray,
    H: np.ndarray,
    size: tuple[int, int],
    mask: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``image`` resampled onto a (w, h) = ``size`` frame whose pixel x shows the
    image's pixel H x (bilinear; pixel centres at integers), and the (h, w) bool
    mask of frame pixels that fall outside the image, behind its projection
    centre or on its ``mask`` (True = hidden; of the image's shape). There the
    frame holds 0."""
    w, h = size
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    out = cv2.warpPerspective(image, H, (w, h), flags=flags)
    shown = np.ones(image.shape[:2], bool) if mask is None else ~np.asarray(mask, bool)
    inside = cv2.warpPerspective(
        shown.view(np.uint8), H, (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP
    )
    outside = inside == 0
    # a homography flips the sign of w across the horizon line; where it differs
    # from the centre's sign, the projected point lies behind the camera (w is
    # linear: no pixel is when the four corners agree)
    a, b, c = H[2]
    centre = np.sign(a * (w - 1) / 2 + b * (h - 1) / 2 + c)
    corners = np.sign(
        [c, a * (w - 1) + c, b * (h - 1) + c, a * (w - 1) + b * (h - 1) + c]
    )
    if (corners != centre).any():
        xs = np.arange(w, dtype=np.float32)[None, :]
        ys = np.arange(h, dtype=np.float32)[:, None]
        outside |= np.sign(a * xs + b * ys + c) != centre
    out[outside] = 0
    return out, outside
