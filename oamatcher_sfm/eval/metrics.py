"""Evaluation metrics, pure NumPy, computed the way LoFTR / SuperGlue compute them.

Angles are in degrees, pixels in the project's convention (centre of the top-left
pixel at (0, 0)). Failures of an estimator are passed as ``np.inf`` errors, so they
count in the denominators of AUCs and proportions.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np


def rotation_angle(R: np.ndarray) -> float:
    """Angle in degrees of the rotation matrix ``R``."""
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)))


def angle_between(v0: np.ndarray, v1: np.ndarray) -> float:
    """Angle in degrees between two vectors (0 if either is zero)."""
    n = np.linalg.norm(v0) * np.linalg.norm(v1)
    if n == 0:
        return 0.0
    return float(np.degrees(np.arccos(np.clip(np.dot(v0, v1) / n, -1.0, 1.0))))


def relative_pose_error(
    T_0to1: np.ndarray, R: np.ndarray, t: np.ndarray, ignore_gt_t_thr: float = 0.0
) -> tuple[float, float]:
    """(translation, rotation) angular errors of an estimate against a 4x4 GT.

    As LoFTR: the translation direction is known up to sign (min(e, 180 - e)), and
    is not scored (0) when the GT baseline is shorter than ``ignore_gt_t_thr``.
    """
    t_gt = T_0to1[:3, 3]
    t_err = angle_between(np.ravel(t), t_gt)
    t_err = min(t_err, 180.0 - t_err)
    if np.linalg.norm(t_gt) < ignore_gt_t_thr:
        t_err = 0.0
    R_err = rotation_angle(np.asarray(R).T @ T_0to1[:3, :3])
    return t_err, R_err


def pose_auc(errors: Sequence[float], thresholds: Sequence[float]) -> list[float]:
    """Area under the recall-vs-error curve up to each threshold, normalised to [0, 1].

    LoFTR's ``error_auc``: errors sorted, recall steps of 1/N from (0, 0),
    integrated with the trapezoid rule up to the threshold. Infinite errors
    (failures) never enter the curve but count in N.
    """
    errors = np.sort(np.asarray(errors, dtype=np.float64))
    if errors.size == 0:
        return [0.0 for _ in thresholds]
    errors = np.concatenate([[0.0], errors])
    recall = np.linspace(0.0, 1.0, errors.size)
    aucs = []
    for thr in thresholds:
        last = int(np.searchsorted(errors, thr))
        x = np.concatenate([errors[:last], [thr]])
        y = np.concatenate([recall[:last], [recall[last - 1]]])
        aucs.append(float(np.trapezoid(y, x) / thr))
    return aucs


def essential_from_pose(T_0to1: np.ndarray) -> np.ndarray:
    """E = [t]x R, so that x1^T E x0 = 0 for normalised coordinates."""
    R, t = T_0to1[:3, :3], T_0to1[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return tx @ R


def normalize_points(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) to normalised camera coordinates (N, 2) with intrinsics K."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    return (points - K[[0, 1], [2, 2]]) / K[[0, 1], [0, 1]]


def symmetric_epipolar_distance(
    pts0: np.ndarray, pts1: np.ndarray, E: np.ndarray, K0: np.ndarray, K1: np.ndarray
) -> np.ndarray:
    """LoFTR's squared symmetric epipolar distance (N,), in normalised coordinates.

    d = (x1^T E x0)^2 (1 / |(E x0)_12|^2 + 1 / |(E^T x1)_12|^2); LoFTR thresholds
    it at 5e-4 (ScanNet) and 1e-4 (MegaDepth).
    """
    x0 = np.concatenate([normalize_points(pts0, K0), np.ones((len(pts0), 1))], 1)
    x1 = np.concatenate([normalize_points(pts1, K1), np.ones((len(pts1), 1))], 1)
    Ex0 = x0 @ E.T
    Etx1 = x1 @ E
    x1Ex0 = np.sum(x1 * Ex0, -1)
    with np.errstate(divide="ignore"):
        return x1Ex0**2 * (
            1.0 / (Ex0[:, 0] ** 2 + Ex0[:, 1] ** 2)
            + 1.0 / (Etx1[:, 0] ** 2 + Etx1[:, 1] ** 2)
        )


def epipolar_precision(distances: np.ndarray, threshold: float) -> float:
    """Fraction of matches under the threshold; 0 for a pair without matches."""
    distances = np.asarray(distances)
    return float(np.mean(distances < threshold)) if distances.size else 0.0


def warp_points(points: np.ndarray, H: np.ndarray) -> np.ndarray:
    """Apply the 3x3 homography H to (N, 2) points."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    x = np.concatenate([points, np.ones((len(points), 1))], 1) @ H.T
    return x[:, :2] / x[:, 2:]


def image_corners(width: int, height: int) -> np.ndarray:
    """The four corner pixels (4, 2), as SuperGlue / LoFTR's HPatches evaluation."""
    w, h = width - 1.0, height - 1.0
    return np.array([[0.0, 0.0], [w, 0.0], [0.0, h], [w, h]])


def corner_error(H_est: np.ndarray, H_gt: np.ndarray, width: int, height: int) -> float:
    """Mean distance in pixels of image B between the corners of A warped by each H."""
    corners = image_corners(width, height)
    diff = warp_points(corners, H_est) - warp_points(corners, H_gt)
    return float(np.mean(np.linalg.norm(diff, axis=1)))


def covisible_grid(
    H_gt: np.ndarray, size_a: tuple[int, int], size_b: tuple[int, int], step: int = 8
) -> np.ndarray:
    """Grid points of image A (every ``step`` px) that H_gt maps inside image B.

    Sizes are (width, height). Points mapped behind the camera (w <= 0) are dropped.
    """
    (wa, ha), (wb, hb) = size_a, size_b
    xs, ys = np.meshgrid(np.arange(0, wa, step), np.arange(0, ha, step))
    grid = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    x = np.concatenate([grid, np.ones((len(grid), 1))], 1) @ H_gt.T
    front = x[:, 2] > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        warped = x[:, :2] / x[:, 2:]
    inside = (
        front
        & (warped[:, 0] >= -0.5)
        & (warped[:, 0] <= wb - 0.5)
        & (warped[:, 1] >= -0.5)
        & (warped[:, 1] <= hb - 0.5)
    )
    return grid[inside]


def covisible_error(H_est: np.ndarray, H_gt: np.ndarray, points: np.ndarray) -> float:
    """Mean distance in pixels of B between points of A warped by H_est and H_gt."""
    if len(points) == 0:
        return float("nan")
    diff = warp_points(points, H_est) - warp_points(points, H_gt)
    return float(np.mean(np.linalg.norm(diff, axis=1)))


def proportions_under(
    errors: Sequence[float], thresholds: Sequence[float]
) -> list[float]:
    """Fraction of errors strictly below each threshold (NaN and inf count as above)."""
    errors = np.asarray(errors, dtype=np.float64)
    if errors.size == 0:
        return [0.0 for _ in thresholds]
    errors = np.where(np.isnan(errors), np.inf, errors)
    return [float(np.mean(errors < t)) for t in thresholds]


def median_error(errors: Sequence[float]) -> float:
    """Median of `errors` with NaN (no error could be computed) as +inf, as
    `proportions_under` counts it; inf for no errors."""
    errors = np.asarray(errors, dtype=np.float64)
    if errors.size == 0:
        return math.inf
    return float(np.median(np.where(np.isnan(errors), np.inf, errors)))


def paired_bootstrap(
    a: Sequence[float],
    b: Sequence[float],
    statistic: Callable[[np.ndarray], float],
    samples: int = 2000,
    seed: int = 0,
) -> tuple[float, float]:
    """``statistic(a) - statistic(b)`` for two runs over the same pairs (``a[i]``
    and ``b[i]`` are one pair's errors) and its standard error by the paired
    bootstrap: pairs drawn with replacement, each with both runs' errors, so that
    what the pairs share (hard pairs are hard for both) does not count as noise."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired errors of one shape needed, got {a.shape}, {b.shape}")
    diff = float(statistic(a) - statistic(b))
    if a.size < 2:
        return diff, math.inf
    draws = np.random.default_rng(seed).integers(0, a.size, (samples, a.size))
    spread = [statistic(a[i]) - statistic(b[i]) for i in draws]
    return diff, float(np.std(spread))
