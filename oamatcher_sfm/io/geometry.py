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
    reads (an RGB or gray array, or `sfm.refine.Pyramid` of one)."""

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
