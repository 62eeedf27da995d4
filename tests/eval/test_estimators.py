"""The pose and homography estimators on synthetic correspondences, known truth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from oamatcher_sfm.eval import metrics
from oamatcher_sfm.eval.homography import HomographyEvalConfig, estimate_homography
from oamatcher_sfm.eval.pose import PoseEvalConfig, estimate_relative_pose

K0 = np.array([[600.0, 0, 320], [0, 610, 240], [0, 0, 1]])
K1 = np.array([[580.0, 0, 300], [0, 585, 250], [0, 0, 1]])


def synthetic_pair(seed: int, n: int = 300, outliers: float = 0.3, noise: float = 0.3):
    """Points in front of both cameras, projected with a known T_0to1, some replaced."""
    rng = np.random.default_rng(seed)
    R = cv2.Rodrigues(np.array([0.05, -0.2, 0.03]))[0]
    t = np.array([0.8, 0.1, 0.15])
    X = np.c_[rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(4, 9, n)]
    x0 = X @ K0.T
    X1 = X @ R.T + t
    x1 = X1 @ K1.T
    k0 = x0[:, :2] / x0[:, 2:] + rng.normal(0, noise, (n, 2))
    k1 = x1[:, :2] / x1[:, 2:] + rng.normal(0, noise, (n, 2))
    bad = rng.random(n) < outliers
    k1[bad] = rng.uniform([0, 0], [640, 480], (bad.sum(), 2))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return k0, k1, T, ~bad


@pytest.mark.parametrize("estimator", ["ransac", "magsac"])
@pytest.mark.parametrize("outliers", [0.0, 0.4])
def test_relative_pose_with_known_truth(estimator, outliers):
    k0, k1, T, good = synthetic_pair(seed=1, outliers=outliers)
    cv2.setRNGSeed(0)
    conf = PoseEvalConfig(ransac_px=0.5, ransac_conf=0.99999, estimator=estimator)
    est = estimate_relative_pose(k0, k1, K0, K1, conf)
    assert est.failure == ""
    t_err, R_err = metrics.relative_pose_error(T, est.R, est.t)
    # Minimal-sample RANSAC without refinement: about a degree at 0.3 px noise.
    assert R_err < 1.0 and t_err < 2.5
    # The inliers are (almost) the true correspondences.
    assert (est.inliers & good).sum() >= 0.8 * good.sum()
    assert (est.inliers & ~good).sum() <= 0.05 * max(1, (~good).sum())


def test_pose_inliers_are_the_matches_in_front_of_both_cameras_as_loftrs():
    # 40 points behind both cameras (z < 0) project to pixels on their epipolar
    # lines: RANSAC keeps them, LoFTR's recoverPose(mask=mask) drops them
    rng = np.random.default_rng(4)
    R = cv2.Rodrigues(np.array([0.05, -0.2, 0.03]))[0]
    t = np.array([0.8, 0.1, 0.15])
    front = np.c_[rng.uniform(-2, 2, 160), rng.uniform(-1.5, 1.5, 160)]
    front = np.c_[front, rng.uniform(4, 9, 160)]
    behind = np.c_[rng.uniform(-2, 2, 40), rng.uniform(-1.5, 1.5, 40)]
    behind = np.c_[behind, rng.uniform(-12, -8, 40)] - t @ R  # z < 0 in both
    X = np.r_[front, behind]
    x0, x1 = X @ K0.T, (X @ R.T + t) @ K1.T
    k0, k1 = x0[:, :2] / x0[:, 2:], x1[:, :2] / x1[:, 2:]
    cv2.setRNGSeed(0)
    est = estimate_relative_pose(k0, k1, K0, K1)
    assert est.failure == ""
    t_err, R_err = metrics.relative_pose_error(
        np.r_[np.c_[R, t], [[0, 0, 0, 1]]], est.R, est.t
    )
    assert R_err < 0.01 and t_err < 0.01
    assert est.inliers.sum() == 160 and est.inliers[:160].all()


def test_pose_failures_are_reported_not_raised(monkeypatch):
    k0, k1, _, _ = synthetic_pair(seed=2)
    few = estimate_relative_pose(k0[:4], k1[:4], K0, K1)
    assert few.R is None and "< 5" in few.failure and few.inliers.shape == (4,)
    # Zero motion (x1 == x0): OpenCV 5.1's 5-point solver asserts in solvePoly
    # (cv2.error) with cv2.RANSAC; whatever the version, no exception escapes.
    static = estimate_relative_pose(k0, k0, K0, K0)
    assert static.inliers.shape == (len(k0),)
    if static.R is None:
        assert static.failure and not static.inliers.any()
    else:
        np.testing.assert_allclose(static.R @ static.R.T, np.eye(3), atol=1e-6)
    if cv2.__version__.startswith("5.1"):
        assert static.failure.startswith("cv2.error")

    def broken(*args, **kwargs):
        raise cv2.error("solvePoly assertion")

    monkeypatch.setattr(cv2, "findEssentialMat", broken)
    failed = estimate_relative_pose(k0, k1, K0, K1)
    assert failed.R is None and failed.failure.startswith("cv2.error")
    assert not failed.inliers.any()


def test_homography_with_known_truth():
    rng = np.random.default_rng(3)
    H = np.array([[0.9, 0.05, 20], [-0.03, 1.1, -10], [2e-4, -1e-4, 1]])
    k0 = rng.uniform([0, 0], [640, 480], (200, 2))
    k1 = metrics.warp_points(k0, H) + rng.normal(0, 0.3, (200, 2))
    k1[:60] = rng.uniform([0, 0], [640, 480], (60, 2))
    cv2.setRNGSeed(0)
    H_est, inliers, failure = estimate_homography(k0, k1, 3.0, HomographyEvalConfig())
    assert failure == ""
    assert metrics.corner_error(H_est, H, 640, 480) < 0.5
    assert inliers[60:].mean() > 0.95 and inliers[:60].mean() < 0.1
    none = estimate_homography(k0[:3], k1[:3], 3.0, HomographyEvalConfig())
    assert none[0] is None and "< 4" in none[2]
